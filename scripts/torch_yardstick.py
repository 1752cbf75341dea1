#!/usr/bin/env python3
"""PyTorch reference for `ssv-train bench`: the same viewpoint network V, timed the same way.

The issue-3 yardstick was measured in PyTorch on a V of another size; per-GMAC speed depends on
the layer shapes, so this script builds *our* V and S (`ssv-core/src/vpnet.rs`, `synthesis.rs`; the `small`,
`mini`, `mini-16` and `paper` presets) in PyTorch and times the bench's parts, so that both can be measured side by side on
the same machine in the same minutes:

- `v_forward_backward`: V forward on the real batch, style MSE + viewpoint heads + mean score,
  backward, Adam;
- `gradient_penalty`: V forward on the interpolates, `autograd.grad(create_graph=True)`, the
  penalty, its backward (the double backward), Adam;
- `s_forward_backward`: the synthesis network S (`ssv-core/src/synthesis.rs`) forward on random
  rotations and styles, a mean-square loss, backward, Adam (mapping network at 0.01x lr);
- `iteration`: the whole SSV iteration as `Trainer::step` runs it with the default config
  (`ssv-train bench`'s `iteration`): the V step (S's images, the critic's scores with the
  drift term and the gradient penalty, `L_sv`, `L_imc` through S and the random-conv perceptual
  network, `L_sym` on the mirror images, one backward, Adam), then the S step (the triple
  batch, V frozen, `L_adv`, `L_sv,pair`, `L_fc` on the mirrored views, Adam, the moving
  average).

It also counts the multiply-accumulates per image of V and S from the layers as they ran
(forward hooks) and prints them beside our formulas (`ssv-train presets`), so a network that
differs from ours shows.

Usage: python3 scripts/torch_yardstick.py [--preset small] [--batch-size 8] [--repeats 5]
[--threads 2] [--json] [--layers] [--check-layers]. `--check-layers` compares V's and S's
convolutions and linears with ours layer for layer (weight shapes against `weights-format.md`,
which our constructors generate; output shape and MACs per image printed) and exits 1 on a
mismatch. `--layers` instead times the forward, input gradient and
weight gradient of each of the `small` S's 3D convolutions at batch 8 on their own, as
`cargo bench -p ssv-core --bench layers3d -- s-layers` does for ours. Needs `torch` (not a dependency of the project; only for this
comparison). Written from our own architecture, not from any released SSV code.
"""

import argparse
import json
import math
import pathlib
import re
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

PRESETS = {
    # resolution, stem, blocks, final, head, style_dim (ssv-core/src/config.rs)
    "small": (64, 32, [32, 64, 128, 256], 256, 128, 64),
    "mini": (32, 16, [32, 64, 128], 128, 64, 32),
    "mini-16": (32, 16, [32, 64, 128], 128, 64, 32),
    "paper": (128, 128, [256, 512, 512, 512, 512], 512, 256, 128),
}
S_PRESETS = {
    # style_half, mapping_layers, blocks3d, post_rotation, projection, blocks2d
    "small": (32, 4, [128, 64, 32], [32, 32, 16, 16], 256, [128, 64, 32]),
    "mini": (16, 4, [64, 32], [32, 16], 128, [64, 32, 16]),
    "mini-16": (16, 4, [64, 32, 8], [8, 8], 128, [64, 32]),
    "paper": (64, 8, [512, 512, 256], [128, 128, 64, 64], 1024, [512, 512, 256, 128]),
}


class EqualConv2d(nn.Module):
    """Equalized learning rate: N(0, 1) weights scaled by 1/sqrt(fan_in) at run time."""

    def __init__(self, cin, cout, k, pad):
        super().__init__()
        self.weight = nn.Parameter(torch.randn(cout, cin, k, k))
        self.bias = nn.Parameter(torch.zeros(cout))
        self.scale = math.sqrt(2.0 / (cin * k * k))
        self.pad = pad

    def forward(self, x):
        return F.conv2d(x, self.weight * self.scale, self.bias, padding=self.pad)


class EqualLinear(nn.Module):
    def __init__(self, cin, cout):
        super().__init__()
        self.weight = nn.Parameter(torch.randn(cout, cin))
        self.bias = nn.Parameter(torch.zeros(cout))
        self.scale = math.sqrt(2.0 / cin)

    def forward(self, x):
        return F.linear(x, self.weight * self.scale, self.bias)


def norm_act(x):
    return F.leaky_relu(F.instance_norm(x, eps=1e-5), 0.2)


def minibatch_stddev(x):
    std = (x.var(0, unbiased=False) + 1e-8).sqrt().mean()
    b, _, h, w = x.shape
    return torch.cat([x, std.reshape(1, 1, 1, 1).expand(b, 1, h, w)], 1)


class AngleNet(nn.Module):
    def __init__(self, f, hidden):
        super().__init__()
        self.fc = EqualLinear(f, hidden)
        self.log_ccss = EqualLinear(hidden, 2)
        self.sign = EqualLinear(hidden, 4)

    def forward(self, x):
        h = F.relu(self.fc(x))
        return F.log_softmax(self.log_ccss(h), -1), self.sign(h)


class ViewpointNet(nn.Module):
    def __init__(self, preset):
        super().__init__()
        _, stem, blocks, f, head, style_dim = PRESETS[preset]
        self.stem = EqualConv2d(3, stem, 1, 0)
        self.blocks = nn.ModuleList()
        cin = stem
        for c in blocks:
            self.blocks.append(nn.ModuleList([EqualConv2d(cin, c, 3, 1), EqualConv2d(c, c, 3, 1)]))
            cin = c
        self.final1 = EqualConv2d(cin + 1, f, 3, 1)
        self.final2 = EqualConv2d(f, f, 4, 0)
        self.score = EqualLinear(f, 1)
        self.style = EqualLinear(f, style_dim)
        self.angles = nn.ModuleList([AngleNet(f, head) for _ in range(3)])

    def forward(self, x):
        x = self.stem(x)
        for c1, c2 in self.blocks:
            x = F.avg_pool2d(norm_act(c2(norm_act(c1(x)))), 2)
        x = norm_act(self.final1(minibatch_stddev(x)))
        x = F.leaky_relu(self.final2(x), 0.2).flatten(1)
        return self.score(x).squeeze(1), self.style(x), [a(x) for a in self.angles]


class EqualConv3d(EqualConv2d):
    def __init__(self, cin, cout):
        super().__init__(cin, cout, 3, 1)
        self.weight = nn.Parameter(torch.randn(cout, cin, 3, 3, 3))
        self.scale = math.sqrt(2.0 / (cin * 27))

    def forward(self, x):
        return F.conv3d(x, self.weight * self.scale, self.bias, padding=1)


class AdaIn(nn.Module):
    def __init__(self, c, style_dim):
        super().__init__()
        self.style = EqualLinear(style_dim, 2 * c)
        self.style.bias.data[:c] = 1.0

    def forward(self, x, w):
        gamma, beta = self.style(w).chunk(2, 1)
        shape = (x.shape[0], -1) + (1,) * (x.dim() - 2)
        x = F.instance_norm(x, eps=1e-5)
        return F.leaky_relu(x * gamma.reshape(shape) + beta.reshape(shape), 0.2)


class StyledBlock(nn.Module):
    def __init__(self, cin, c, style_dim, conv):
        super().__init__()
        self.conv1 = conv(cin, c) if cin else None
        self.adain1 = AdaIn(c, style_dim)
        self.conv2 = conv(c, c)
        self.adain2 = AdaIn(c, style_dim)

    def forward(self, x, w):
        x = self.conv1(x) if self.conv1 is not None else x
        return self.adain2(self.conv2(self.adain1(x, w)), w)


class SynthesisNet(nn.Module):
    def __init__(self, preset):
        super().__init__()
        half, depth, b3, post, proj, b2 = S_PRESETS[preset]
        self.half = half
        self.mapping = nn.ModuleList([EqualLinear(half, half) for _ in range(depth)])
        self.constant = nn.Parameter(torch.randn(1, b3[0], 4, 4, 4))
        self.blocks3d = nn.ModuleList(
            StyledBlock(b3[i - 1] if i else None, c, half, EqualConv3d) for i, c in enumerate(b3)
        )
        chans = [b3[-1]] + post
        self.post = nn.ModuleList(EqualConv3d(chans[i], chans[i + 1]) for i in range(len(post)))
        vol = 4 << (len(b3) - 1)
        self.projection = EqualConv2d(post[-1] * vol, proj, 1, 0)
        self.slope = nn.Parameter(torch.full((proj,), 0.25))
        chans = [proj] + b2
        self.blocks2d = nn.ModuleList(
            StyledBlock(chans[i], chans[i + 1], half, lambda a, b: EqualConv2d(a, b, 3, 1))
            for i in range(len(b2))
        )
        self.to_rgb = EqualConv2d(b2[-1], 3, 1, 0)

    def map(self, z):
        z = z * (z.square().mean(1, keepdim=True) + 1e-8).rsqrt()
        for layer in self.mapping:
            z = F.leaky_relu(layer(z), 0.2)
        return z

    def forward(self, rotation, style):
        b = style.shape[0]
        w3, w2 = self.map(style[:, : self.half]), self.map(style[:, self.half :])
        x = self.constant.expand(b, -1, -1, -1, -1)
        for i, block in enumerate(self.blocks3d):
            if i:
                x = F.interpolate(x, scale_factor=2, mode="trilinear", align_corners=False)
            x = block(x, w3)
        theta = torch.cat([rotation, torch.zeros(b, 3, 1)], 2)
        grid = F.affine_grid(theta, list(x.shape), align_corners=False)
        x = F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        for conv in self.post:
            x = F.leaky_relu(conv(x), 0.2)
        _, c, d, h, w = x.shape
        x = F.prelu(self.projection(x.reshape(b, c * d, h, w)), self.slope)
        for i, block in enumerate(self.blocks2d):
            if i:
                x = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)
            x = block(x, w2)
        return self.to_rgb(x)


def s_macs_per_image(preset):
    half, depth, b3, post, proj, b2 = S_PRESETS[preset]
    adain = lambda c: 2 * 2 * c * half
    macs, cin = 2 * depth * half * half, None
    for i, c in enumerate(b3):
        vox = (4 << i) ** 3
        macs += (vox * 27 * cin * c if cin else 0) + vox * 27 * c * c + adain(c)
        cin = c
    vol = 4 << (len(b3) - 1)
    for o in post:
        macs += vol**3 * 27 * cin * o
        cin = o
    macs += vol * vol * cin * vol * proj
    cin = proj
    for i, o in enumerate(b2):
        side = vol << i
        macs += side * side * 9 * (cin * o + o * o) + adain(o)
        cin = o
    return macs + (vol << (len(b2) - 1)) ** 2 * cin * 3


def macs_per_image(preset):
    r, stem, blocks, f, _, _ = PRESETS[preset]
    macs, cin, hw = 3 * stem * r * r, stem, r
    for c in blocks:
        macs += (cin * c + c * c) * 9 * hw * hw
        cin, hw = c, hw // 2
    return macs + (cin + 1) * f * 9 * hw * hw + f * f * 16


def timed(repeats, f):
    f()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        times.append(time.perf_counter() - t0)
    times.sort()
    return {"median_s": times[len(times) // 2], "min_s": times[0]}


# ---------------------------------------------------------------------------------------------
# The whole iteration, as `Trainer::step` does it with `TrainConfig::default()` (the config
# `ssv-train bench` times): the V step with every term, then the S step and S's moving average.

# Signs (cos, sin) of the four sign classes; a mirror negates the azimuth and the tilt, which
# swaps classes 0 <-> 1 and 2 <-> 3 (docs/method.md).
CLASS_SIGNS = torch.tensor([[1.0, 1.0], [1.0, -1.0], [-1.0, 1.0], [-1.0, -1.0]])
FLIP_CLASS = torch.tensor([1, 0, 3, 2])
RANGES = [(-1.4, 1.4), (-1.2, 1.2), (-0.75, 0.75)]  # TrainConfig::default()'s sampling


def sample(b, style_dim):
    """Viewpoints in the default ranges, their targets and rotations, and uniform styles."""
    angles = torch.stack([torch.empty(b).uniform_(lo, hi) for lo, hi in RANGES], 1)
    cos, sin = angles.cos(), angles.sin()
    ccss = torch.stack([cos.square(), sin.square()], 2)
    cls = (cos < 0).long() * 2 + (sin < 0).long()
    return rotations(cos, sin), ccss, cls, torch.rand(b, style_dim) * 2 - 1


def rotations(cos, sin):
    """R = R_az R_el R_ct from (B, 3) cosines and sines (docs/method.md)."""
    ca, ce, ct = cos.unbind(1)
    sa, se, st = sin.unbind(1)
    one, zero = torch.ones_like(ca), torch.zeros_like(ca)
    r_az = torch.stack([ca, zero, sa, zero, one, zero, -sa, zero, ca], 1).reshape(-1, 3, 3)
    r_el = torch.stack([one, zero, zero, zero, ce, -se, zero, se, ce], 1).reshape(-1, 3, 3)
    r_ct = torch.stack([ct, -st, zero, st, ct, zero, zero, zero, one], 1).reshape(-1, 3, 3)
    return r_az @ r_el @ r_ct


def viewpoint_loss(heads, ccss, cls):
    loss = 0.0
    for k, (log_ccss, sign_logits) in enumerate(heads):
        loss = loss - (ccss[:, k] * log_ccss).sum(1).mean() + F.cross_entropy(sign_logits, cls[:, k])
    return loss


def cos_sin(heads):
    cs = []
    for log_ccss, sign_logits in heads:
        signs = CLASS_SIGNS[sign_logits.argmax(1)]
        cs.append((log_ccss * 0.5).exp() * signs)
    cs = torch.stack(cs, 1)
    return cs[..., 0], cs[..., 1]


class RandomConv(nn.Module):
    """The default perceptual network: [conv3x3 -> LReLU -> x0.5] with 32, 64, 128 channels,
    each stage's output scaled to unit mean square (ssv-train/src/train/perceptual.rs)."""

    def __init__(self, channels=(32, 64, 128)):
        super().__init__()
        cin, self.weights = 3, []
        for c in channels:
            self.weights.append(torch.randn(c, cin, 3, 3) * math.sqrt(2.0 / (cin * 9)))
            cin = c

    def forward(self, x):
        feats = []
        for w in self.weights:
            x = F.leaky_relu(F.conv2d(x, w, padding=1), 0.2)
            feats.append((x / (x.square().mean((1, 2, 3), keepdim=True) + 1e-8).sqrt()).flatten(1))
            x = F.avg_pool2d(x, 2)
        return torch.cat(feats, 1)


def iteration_step(v, opt_v, s_net, s_frozen, s_ema, opt_s, phi, b, r):
    """One SSV iteration with the default config (ssv-train/src/train/trainer.rs)."""
    style_dim = 2 * s_net.half
    real = torch.rand(b, 3, r, r) * 2 - 1
    mirrored = real.flip(3)
    # V step, S frozen.
    rot, ccss, cls, z = sample(b, style_dim)
    with torch.no_grad():
        fake = s_frozen(rot, z)
    score_real, style_real, heads_real = v(real)
    score_fake, style_fake, heads_fake = v(fake)
    eps = torch.rand(b, 1, 1, 1)
    x_hat = (fake + (real - fake) * eps).requires_grad_(True)
    (grad,) = torch.autograd.grad(v(x_hat)[0].sum(), x_hat, create_graph=True)
    gp = ((grad.square().flatten(1).sum(1) + 1e-8).sqrt() - 1).square().mean()
    l_dis = -score_real.mean() + score_fake.mean() + 0.001 * score_real.square().mean() + 10 * gp
    l_sv = F.mse_loss(style_fake, z) + viewpoint_loss(heads_fake, ccss, cls)
    cos, sin = cos_sin(heads_real)
    reconstructed = s_frozen(rotations(cos, sin), style_real)
    a, c = phi(real), phi(reconstructed)
    l_imc = (1 - F.cosine_similarity(a, c, dim=1, eps=1e-8)).mean()
    _, _, heads_mirrored = v(mirrored)
    targets = [(lc.exp().detach(), FLIP_CLASS[sl.argmax(1)]) for lc, sl in heads_real]
    t_ccss = torch.stack([t[0] for t in targets], 1)
    t_cls = torch.stack([t[1] for t in targets], 1)
    l_sym = viewpoint_loss(heads_mirrored, t_ccss, t_cls)
    loss_v = l_dis + 0.8 * l_sv + 0.4 * l_imc + 0.4 * l_sym
    opt_v.zero_grad(set_to_none=True)
    loss_v.backward()
    opt_v.step()
    # S step, V frozen: the triple batch (z0, v0), (z0, v1), (z1, v0) and the flip images.
    g = max(-(-b // 3), 1)
    rot0, ccss0, cls0, z0 = sample(g, style_dim)
    rot1, ccss1, cls1, z1 = sample(g, style_dim)
    rot_t = torch.cat([rot0, rot1, rot0])
    z_t = torch.cat([z0, z0, z1])
    images = s_net(rot_t, z_t)
    for p in v.parameters():
        p.requires_grad_(False)
    score, style_out, heads = v(images)
    l_adv = -score.mean()
    l_pair = F.mse_loss(style_out, z_t) + viewpoint_loss(
        heads, torch.cat([ccss0, ccss1, ccss0]), torch.cat([cls0, cls1, cls0])
    )
    m = torch.tensor([-1.0, 1.0, 1.0])
    flipped_view = s_net(rot0 * (m[:, None] * m[None, :]), z0)  # R(-a, e, -t) = M R M
    l_fc = F.smooth_l1_loss(flipped_view, images[:g].flip(3).detach())
    loss_s = l_adv + 0.8 * l_pair + 0.5 * l_fc
    opt_s.zero_grad(set_to_none=True)
    loss_s.backward()
    opt_s.step()
    for p in v.parameters():
        p.requires_grad_(True)
    with torch.no_grad():
        for p_ema, p_s, p_f in zip(s_ema.parameters(), s_net.parameters(), s_frozen.parameters()):
            p_ema.lerp_(p_s, 1 - 0.999)
            p_f.copy_(p_s)


def count_macs(module, run):
    """Multiply-accumulates of every conv and linear that `run` executes in `module`, counted
    from the shapes the layers see (forward hooks), not from a formula."""
    total = [0]

    def hook(layer, inputs, output):
        if isinstance(layer, (EqualConv2d, EqualConv3d)):
            k = layer.weight[0].numel()  # Cin * kernel volume
            total[0] += output.numel() * k
        elif isinstance(layer, EqualLinear):
            total[0] += output.numel() * layer.weight.shape[1]

    handles = [m.register_forward_hook(hook) for m in module.modules()]
    with torch.no_grad():
        run()
    for h in handles:
        h.remove()
    return total[0]


SMALL_S_CONV3D = [(128, 128, 4), (128, 64, 8), (64, 64, 8), (64, 32, 16), (32, 32, 16),
                  (32, 16, 16), (16, 16, 16)]


def layers(batch, repeats):
    print(f"PyTorch {torch.__version__}, small S's conv3d layers, batch {batch}, k 3, pad 1:"
          " ms (GFLOP/s), each part alone")
    print("| Cin->Cout @side | forward | input grad | weight grad |")
    print("|---|---|---|---|")
    for ci, co, n in SMALL_S_CONV3D:
        x, w = torch.randn(batch, ci, n, n, n), torch.randn(co, ci, 3, 3, 3) * 0.05
        flop = 2.0 * batch * ci * co * 27 * n**3
        with torch.no_grad():
            fwd = timed(repeats, lambda: F.conv3d(x, w, padding=1))["median_s"]
        xr, wr = x.clone().requires_grad_(True), w.clone().requires_grad_(True)
        # Only x, or only w, requires grad: the backward computes that one gradient.
        y_dx = F.conv3d(xr, w, padding=1).sum()
        dx = timed(repeats, lambda: y_dx.backward(retain_graph=True))["median_s"]
        y_dw = F.conv3d(x, wr, padding=1).sum()
        dw = timed(repeats, lambda: y_dw.backward(retain_graph=True))["median_s"]
        cell = lambda s: f"{s * 1e3:.2f} ({flop / s / 1e9:.0f})"
        print(f"| {ci}->{co} @{n} | {cell(fwd)} | {cell(dx)} | {cell(dw)} |")


def our_tensor_prefix(net, module_name):
    """The name our checkpoints give a yardstick module's tensors (`weights-format.md`)."""
    name = module_name
    if net == "v":
        name = re.sub(r"^blocks\.(\d+)\.0$", r"blocks.\1.conv1", name)
        name = re.sub(r"^blocks\.(\d+)\.1$", r"blocks.\1.conv2", name)
        name = {"final1": "final.conv1", "final2": "final.conv2"}.get(name, name)
        name = re.sub(r"^angles\.(\d)\.",
                      lambda m: ["azimuth", "elevation", "tilt"][int(m.group(1))] + ".", name)
    else:
        name = re.sub(r"^post\.", "post_rotation.", name)
    return f"{net}.{name}"


def our_shapes(preset):
    """Tensor name -> shape in `preset`, from the tables `weights-format.md` generates from our
    constructors."""
    text = (pathlib.Path(__file__).resolve().parent.parent / "weights-format.md").read_text()
    text = text.split("<!-- BEGIN GENERATED shape-tables -->")[1].split("<!-- END")[0]
    shapes, column = {}, None
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) > 1 and cells[0] in ("V tensor", "S tensor"):
            column = cells.index(preset) if preset in cells else None
        elif column is not None and cells[0].startswith("`"):
            shape = cells[column]
            if shape != "—":
                shapes[cells[0].strip("`")] = json.loads(shape)
    return shapes


def check_layers(preset):
    """Every convolution and linear of the yardstick's V and S, layer for layer, against ours:
    the weight's shape, and (printed) the output shape per image and the MACs the layer ran.
    Returns the number of mismatches."""
    torch.manual_seed(0)
    r, style_dim = PRESETS[preset][0], PRESETS[preset][5]
    ours = our_shapes(preset)
    v, s_net = ViewpointNet(preset), SynthesisNet(preset)
    runs = {"v": (v, lambda: v(torch.rand(2, 3, r, r))),
            "s": (s_net, lambda: s_net(torch.linalg.qr(torch.randn(2, 3, 3))[0],
                                        torch.randn(2, 2 * S_PRESETS[preset][0])))}
    bad, seen = 0, set()
    print(f"| layer | weight (ours) | weight (yardstick) | output per image | MACs per image |")
    print("|---|---|---|---|---|")
    for net, (module, run) in runs.items():
        rows = []
        names = {m: n for n, m in module.named_modules()}

        def hook(layer, inputs, output, rows=rows, names=names):
            if isinstance(layer, (EqualConv2d, EqualLinear)):
                per_image = list(output.shape[1:])
                macs = output[0].numel() * layer.weight[0].numel()
                rows.append((names[layer], list(layer.weight.shape), per_image, macs))

        handles = [m.register_forward_hook(hook) for m in module.modules()]
        with torch.no_grad():
            run()
        for h in handles:
            h.remove()
        for module_name, weight, output, macs in rows:
            name = our_tensor_prefix(net, module_name) + ".weight"
            seen.add(name)
            mine = ours.get(name)
            ok = mine == weight
            bad += not ok
            print(f"| `{name[:-7]}` | {mine} | {weight}{'' if ok else ' MISMATCH'} | {output} | {macs:,} |")
    # Every weight of ours that is a conv or linear weight must have been run by the yardstick.
    missing = [n for n, shape in ours.items()
               if n.endswith(".weight") and len(shape) >= 2 and n not in seen]
    for n in missing:
        print(f"| `{n}` | {ours[n]} | not run by the yardstick MISMATCH | | |")
    return bad + len(missing)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--preset", default="small", choices=sorted(PRESETS))
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", action="store_true")
    p.add_argument("--layers", action="store_true")
    p.add_argument("--check-layers", action="store_true",
                   help="compare V's and S's layers with ours, layer for layer, and exit")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    if a.check_layers:
        sys.exit(1 if check_layers(a.preset) else 0)
    if a.layers:
        layers(a.batch_size, max(a.repeats, 9))
        return
    torch.manual_seed(0)
    r, style_dim, b = PRESETS[a.preset][0], PRESETS[a.preset][5], a.batch_size

    v = ViewpointNet(a.preset)
    opt = torch.optim.Adam(v.parameters(), lr=1e-4, betas=(0.0, 0.99))
    real = torch.rand(b, 3, r, r) * 2 - 1
    fake = torch.rand(b, 3, r, r) * 2 - 1
    style = torch.randn(b, style_dim)
    ccss = torch.softmax(torch.randn(b, 2), -1)
    sign = torch.randint(0, 4, (b,))
    eps = torch.rand(b, 1, 1, 1)

    def v_step():
        score, z, heads = v(real)
        loss = F.mse_loss(z, style) + score.mean()
        for log_ccss, sign_logits in heads:
            loss = loss - (ccss * log_ccss).sum(1).mean() + F.cross_entropy(sign_logits, sign)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    def gp_step():
        x_hat = (fake + (real - fake) * eps).requires_grad_(True)
        score = v(x_hat)[0]
        (grad,) = torch.autograd.grad(score.sum(), x_hat, create_graph=True)
        gp = ((grad.square().flatten(1).sum(1) + 1e-8).sqrt() - 1).square().mean()
        opt.zero_grad(set_to_none=True)
        gp.backward()
        opt.step()

    s_net = SynthesisNet(a.preset)
    mapping = [p for n, p in s_net.named_parameters() if n.startswith("mapping.")]
    rest = [p for n, p in s_net.named_parameters() if not n.startswith("mapping.")]
    opt_s = torch.optim.Adam(
        [{"params": rest}, {"params": mapping, "lr": 1e-6}], lr=1e-4, betas=(0.0, 0.99)
    )
    rotation = torch.linalg.qr(torch.randn(b, 3, 3))[0]
    s_style = torch.randn(b, 2 * S_PRESETS[a.preset][0])

    def s_step():
        loss = s_net(rotation, s_style).square().mean()
        opt_s.zero_grad(set_to_none=True)
        loss.backward()
        opt_s.step()

    s_frozen, s_ema = SynthesisNet(a.preset), SynthesisNet(a.preset)
    s_frozen.load_state_dict(s_net.state_dict())
    s_ema.load_state_dict(s_net.state_dict())
    for p in list(s_frozen.parameters()) + list(s_ema.parameters()):
        p.requires_grad_(False)
    phi = RandomConv()
    iteration = timed(
        a.repeats, lambda: iteration_step(v, opt, s_net, s_frozen, s_ema, opt_s, phi, b, r)
    )
    # MACs per image of the layers as they ran, against our formula (ssv-train presets).
    v_macs = count_macs(v, lambda: v(real)) // b
    s_macs = count_macs(s_net, lambda: s_net(rotation, s_style)) // b
    report = {
        "preset": a.preset,
        "iteration": iteration,
        "v_gmacs_counted": v_macs * 1e-9,
        "s_gmacs_counted": s_macs * 1e-9,
        "batch_size": b,
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "v_gmacs": macs_per_image(a.preset) * 1e-9,
        "v_forward_backward": timed(a.repeats, v_step),
        "gradient_penalty": timed(a.repeats, gp_step),
        "s_gmacs": s_macs_per_image(a.preset) * 1e-9,
        "s_forward_backward": timed(a.repeats, s_step),
    }
    if a.json:
        print(json.dumps(report))
    else:
        print(f"PyTorch {report['torch']}, {a.threads} threads, preset {a.preset} batch {b}"
              f" (V {report['v_gmacs']:.3f} GMACs per image), median of {a.repeats}")
        print(f"MACs per image counted from the layers as they ran: V {v_macs * 1e-9:.4f} G,"
              f" S {s_macs * 1e-9:.4f} G (formulas: V {report['v_gmacs']:.4f}, S {report['s_gmacs']:.4f})")
        t = report["iteration"]
        print(f"{'iteration':20} {t['median_s']:8.3f} s  min {t['min_s']:.3f}")
        for part in ["v_forward_backward", "gradient_penalty", "s_forward_backward"]:
            t = report[part]
            g = report["s_gmacs" if part.startswith("s_") else "v_gmacs"] * b
            print(f"{part:20} {t['median_s']:8.3f} s  min {t['min_s']:.3f}  "
                  f"{t['median_s'] / g:.3f} s per GMAC x batch")


if __name__ == "__main__":
    main()
