//! Fully connected layer with equalized learning rate (docs/method.md, "Networks": V's heads,
//! S's mapping network and AdaIN style maps).

use candle_core::{bail, Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

/// `y = scale * x W^T + b`, `W` (out, in) stored N(0, 1), `scale = sqrt(2 / in)`.
#[derive(Debug, Clone)]
pub struct EqualLinear {
    weight: Tensor,
    bias: Tensor,
    scale: f64,
}

impl EqualLinear {
    /// `weight` (out, in) ~ N(0, 1), `bias` (out) = 0.
    pub fn new(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Self> {
        Self::new_with_bias(in_dim, out_dim, Init::Const(0.), vb)
    }

    /// As [`EqualLinear::new`] with a chosen bias initialisation (AdaIN starts at gamma = 1).
    pub fn new_with_bias(
        in_dim: usize,
        out_dim: usize,
        bias_init: Init,
        vb: VarBuilder,
    ) -> Result<Self> {
        if in_dim == 0 || out_dim == 0 {
            bail!("EqualLinear: empty layer {in_dim} -> {out_dim}")
        }
        let weight = vb.get_with_hints(
            (out_dim, in_dim),
            "weight",
            Init::Randn {
                mean: 0.,
                stdev: 1.,
            },
        )?;
        let bias = vb.get_with_hints(out_dim, "bias", bias_init)?;
        Ok(Self {
            weight,
            bias,
            scale: (2.0 / in_dim as f64).sqrt(),
        })
    }

    /// The stored, unscaled weight (out, in).
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    pub fn bias(&self) -> &Tensor {
        &self.bias
    }

    /// `sqrt(2 / in)`.
    pub fn scale(&self) -> f64 {
        self.scale
    }

    /// The inference form: the scale folded into a detached copy of the weight, once.
    pub fn folded(&self) -> Result<FoldedLinear> {
        Ok(FoldedLinear {
            weight: (self.weight.detach() * self.scale)?,
            bias: self.bias.detach(),
        })
    }
}

impl Module for EqualLinear {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        // Scaling the (batch, out) product instead of the (out, in) weight: batches here are far
        // smaller than the layers' fan-in, so this is the cheaper of the two equal forms.
        affine(xs, &self.weight)?
            .affine(self.scale, 0.)?
            .broadcast_add(&self.bias)
    }
}

/// An [`EqualLinear`] frozen for inference (see [`EqualLinear::folded`]); not differentiable
/// with respect to its parameters.
#[derive(Debug, Clone)]
pub struct FoldedLinear {
    weight: Tensor,
    bias: Tensor,
}

impl FoldedLinear {
    /// The effective weight (out, in), `scale * stored weight`.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    pub fn bias(&self) -> &Tensor {
        &self.bias
    }
}

impl Module for FoldedLinear {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        affine(xs, &self.weight)?.broadcast_add(&self.bias)
    }
}

/// `xs W^T` for `xs` (..., in): a plain matmul for (batch, in), leading axes folded into rows.
fn affine(xs: &Tensor, weight: &Tensor) -> Result<Tensor> {
    let (out_dim, in_dim) = weight.dims2()?;
    if xs.dims().last() != Some(&in_dim) {
        bail!(
            "EqualLinear: input {:?} does not end in the layer's {in_dim} features",
            xs.dims()
        )
    }
    match xs.rank() {
        2 => xs.matmul(&weight.t()?),
        _ => {
            let mut shape = xs.dims().to_vec();
            *shape.last_mut().expect("rank checked above") = out_dim;
            xs.reshape(((), in_dim))?
                .matmul(&weight.t()?)?
                .reshape(shape)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::{assert_close, finite_diff, flat, tensor, values};
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    /// y[n, o] = scale * sum_i w[o, i] x[n, i] + b[o], in f64 loops.
    fn naive(
        x: &[f64],
        w: &[f64],
        b: &[f64],
        (n, i_dim, o_dim): (usize, usize, usize),
    ) -> Vec<f64> {
        let scale = (2.0 / i_dim as f64).sqrt();
        let mut y = vec![0.; n * o_dim];
        for r in 0..n {
            for o in 0..o_dim {
                let dot: f64 = (0..i_dim)
                    .map(|i| w[o * i_dim + i] * x[r * i_dim + i])
                    .sum();
                y[r * o_dim + o] = scale * dot + b[o];
            }
        }
        y
    }

    fn layer(i: usize, o: usize) -> (VarMap, EqualLinear) {
        let map = VarMap::new();
        let lin = EqualLinear::new(
            i,
            o,
            VarBuilder::from_varmap(&map, DType::F64, &Device::Cpu),
        )
        .unwrap();
        map.data().lock().unwrap()["bias"]
            .set(&tensor(&values(o, 9), &[o]))
            .unwrap();
        (map, lin)
    }

    #[test]
    fn forward_and_folded_match_naive_loops() {
        let (n, i, o) = (3, 5, 4);
        let (map, lin) = layer(i, o);
        let names: Vec<String> = map.data().lock().unwrap().keys().cloned().collect();
        assert!(
            names.contains(&"weight".into()) && names.contains(&"bias".into()),
            "{names:?}"
        );
        assert_eq!(lin.weight().dims(), &[o, i]);
        let x = values(n * i, 1);
        let want = naive(&x, &flat(lin.weight()), &flat(lin.bias()), (n, i, o));
        let xt = tensor(&x, &[n, i]);
        assert_close(&flat(&lin.forward(&xt).unwrap()), &want, 1e-14, "forward");
        assert_close(
            &flat(&lin.folded().unwrap().forward(&xt).unwrap()),
            &want,
            1e-14,
            "folded",
        );
        // Leading axes broadcast: (1, n, in) gives the same rows.
        let y3 = lin.forward(&xt.unsqueeze(0).unwrap()).unwrap();
        assert_eq!(y3.dims(), &[1, n, o]);
        assert_close(&flat(&y3), &want, 1e-14, "rank 3");
        let y1 = lin.forward(&tensor(&x[..i], &[i])).unwrap();
        assert_eq!(y1.dims(), &[o]);
        assert_close(&flat(&y1), &want[..o], 1e-14, "rank 1");
        assert!(
            lin.forward(&tensor(&x, &[i, n])).is_err(),
            "wrong feature count"
        );
    }

    #[test]
    fn gradients_match_finite_differences() {
        let (n, i, o) = (3, 5, 4);
        let (map, lin) = layer(i, o);
        let x0 = values(n * i, 2);
        let r = tensor(&values(n * o, 3), &[n, o]);
        let loss = |x: &Tensor| {
            lin.forward(x)
                .unwrap()
                .sqr()
                .unwrap()
                .mul(&r)
                .unwrap()
                .sum_all()
                .unwrap()
        };
        let xv = candle_core::Var::from_tensor(&tensor(&x0, &[n, i])).unwrap();
        let grads = loss(&xv).backward().unwrap();
        let value = |t: Tensor| t.to_scalar::<f64>().unwrap();
        let fd_x = finite_diff(|x| value(loss(&tensor(x, &[n, i]))), &x0, 1e-5);
        assert_close(&flat(grads.get(&xv).unwrap()), &fd_x, 1e-7, "dx");
        let vars = map.data().lock().unwrap().clone();
        let x = tensor(&x0, &[n, i]);
        for name in ["weight", "bias"] {
            let v = &vars[name];
            let v0 = flat(v.as_tensor());
            let fd = finite_diff(
                |p| {
                    v.set(&tensor(p, v.dims())).unwrap();
                    value(loss(&x))
                },
                &v0,
                1e-5,
            );
            v.set(&tensor(&v0, v.dims())).unwrap();
            assert_close(&flat(grads.get(v).unwrap()), &fd, 1e-7, name);
        }
    }
}
