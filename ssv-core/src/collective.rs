//! Sums across the parts of a batch that is split over threads (data parallelism inside one
//! training step, docs/performance.md, "One run on several cores").
//!
//! Each part runs the same code on its own rows, on its own thread. Nearly every loss is a mean
//! of per-image terms, so the parts' gradients simply add up; the one statistic that couples a
//! batch is V's minibatch-stddev channel. [`Member::all_reduce_sum`] gives every part the sum
//! of one tensor over all parts, and is differentiable: its gradient is the same sum of the
//! parts' incoming gradients, so a statistic built from it has the unsplit batch's value and
//! the unsplit batch's gradient, through a gradient penalty's double backward too.
//!
//! Collective calls block until every part has made the same call, so all parts must make
//! them in one order. They do when they run one function on rows of one batch: a forward pass
//! calls them in program order, and candle's backward visits a graph's nodes in an order fixed
//! by its structure, which the parts share. A part that fails calls [`Group::abort`] (the
//! runner does it), which wakes the others with an error instead of leaving them waiting.

use std::cell::RefCell;
use std::sync::{Arc, Condvar, Mutex, MutexGuard};

use candle_core::{bail, CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};

/// The parts of one split batch, and the rendezvous of their collective calls.
#[derive(Debug)]
pub struct Group {
    parts: usize,
    state: Mutex<State>,
    changed: Condvar,
}

#[derive(Debug, Default)]
struct State {
    /// Contributions to the round being filled, by rank.
    slots: Vec<Option<Vec<f64>>>,
    arrived: usize,
    /// The finished round's sum, while its parts are still collecting it.
    sum: Option<Arc<Vec<f64>>>,
    collected: usize,
    aborted: bool,
}

impl Group {
    /// A group of `parts` parts (at least one).
    pub fn new(parts: usize) -> Arc<Self> {
        assert!(parts > 0, "a group needs at least one part");
        Arc::new(Self {
            parts,
            state: Mutex::new(State {
                slots: vec![None; parts],
                ..State::default()
            }),
            changed: Condvar::new(),
        })
    }

    pub fn parts(&self) -> usize {
        self.parts
    }

    /// Part `rank`'s handle. Panics if `rank` is not below [`Self::parts`].
    pub fn member(self: &Arc<Self>, rank: usize) -> Member {
        assert!(rank < self.parts, "rank {rank} of {} parts", self.parts);
        Member {
            group: Arc::clone(self),
            rank,
        }
    }

    /// Wakes every part waiting in a collective call, and every later call, with an error.
    pub fn abort(&self) {
        self.lock().aborted = true;
        self.changed.notify_all();
    }

    fn lock(&self) -> MutexGuard<'_, State> {
        // A part that panicked mid-call leaves a consistent state (it only ever panics outside
        // the lock's critical sections), and the runner aborts the group.
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn wait<'a>(&self, guard: MutexGuard<'a, State>) -> MutexGuard<'a, State> {
        self.changed.wait(guard).unwrap_or_else(|e| e.into_inner())
    }

    /// The element-wise sum of every part's `values`, summed in rank order so that every part
    /// gets the same bits.
    fn exchange(&self, rank: usize, values: Vec<f64>) -> Result<Arc<Vec<f64>>> {
        let mut state = self.lock();
        // The previous round's sum is still being collected: wait for it to clear.
        while state.sum.is_some() && !state.aborted {
            state = self.wait(state);
        }
        if state.aborted {
            bail!("collective sum: another part of the batch failed");
        }
        if state.slots[rank].is_some() {
            bail!("collective sum: part {rank} called twice in one round");
        }
        state.slots[rank] = Some(values);
        state.arrived += 1;
        if state.arrived == self.parts {
            let parts: Vec<Vec<f64>> = state.slots.iter_mut().map(|s| s.take().unwrap()).collect();
            let len = parts[0].len();
            if let Some(bad) = parts.iter().position(|p| p.len() != len) {
                state.aborted = true;
                self.changed.notify_all();
                bail!(
                    "collective sum: part {bad} gave {} values, part 0 gave {len}",
                    parts[bad].len()
                );
            }
            let mut sum = parts[0].clone();
            for part in &parts[1..] {
                for (s, v) in sum.iter_mut().zip(part) {
                    *s += v;
                }
            }
            state.sum = Some(Arc::new(sum));
            state.arrived = 0;
            state.collected = 0;
            self.changed.notify_all();
        } else {
            while state.sum.is_none() && !state.aborted {
                state = self.wait(state);
            }
            if state.aborted {
                bail!("collective sum: another part of the batch failed");
            }
        }
        let sum = Arc::clone(state.sum.as_ref().expect("the round's sum is set"));
        state.collected += 1;
        if state.collected == self.parts {
            state.sum = None;
            self.changed.notify_all();
        }
        Ok(sum)
    }
}

/// One part's handle on its [`Group`].
#[derive(Debug, Clone)]
pub struct Member {
    group: Arc<Group>,
    rank: usize,
}

impl Member {
    pub fn rank(&self) -> usize {
        self.rank
    }

    pub fn group(&self) -> &Arc<Group> {
        &self.group
    }

    /// `x` summed over every part (each part passes a tensor of one shape): the same value on
    /// every part, differentiable, with the summed incoming gradients as its gradient. f32 or
    /// f64 on the CPU.
    pub fn all_reduce_sum(&self, x: &Tensor) -> Result<Tensor> {
        x.contiguous()?.apply_op1(AllReduceSum(self.clone()))
    }
}

struct AllReduceSum(Member);

impl CustomOp1 for AllReduceSum {
    fn name(&self) -> &'static str {
        "ssv-all-reduce-sum"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let Some((start, end)) = layout.contiguous_offsets() else {
            bail!("{}: input must be contiguous", self.name())
        };
        let Member { group, rank } = &self.0;
        let out = match storage {
            CpuStorage::F32(x) => {
                let values = x[start..end].iter().map(|&v| f64::from(v)).collect();
                let sum = group.exchange(*rank, values)?;
                CpuStorage::F32(sum.iter().map(|&v| v as f32).collect())
            }
            CpuStorage::F64(x) => {
                let sum = group.exchange(*rank, x[start..end].to_vec())?;
                CpuStorage::F64(sum.to_vec())
            }
            _ => bail!("{}: f32 or f64 expected", self.name()),
        };
        Ok((out, layout.shape().clone()))
    }

    /// `y_p = sum_q x_q` on every part, so `dL/dx_q = sum_p dL/dy_p`: the same collective
    /// sum, applied to the gradients (and itself differentiable).
    fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        self.0.all_reduce_sum(grad).map(Some)
    }
}

thread_local! {
    static CURRENT: RefCell<Option<Member>> = const { RefCell::new(None) };
}

/// Runs `f` with `member` as this thread's part: batch statistics computed inside (the
/// minibatch-stddev channel) are summed over the group instead of over this thread's rows.
pub fn as_member<R>(member: Member, f: impl FnOnce() -> R) -> R {
    struct Restore(Option<Member>);
    impl Drop for Restore {
        fn drop(&mut self) {
            CURRENT.with(|c| *c.borrow_mut() = self.0.take());
        }
    }
    let _restore = Restore(CURRENT.with(|c| c.borrow_mut().replace(member)));
    f()
}

/// This thread's part, inside [`as_member`].
pub fn current() -> Option<Member> {
    CURRENT.with(|c| c.borrow().clone())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    /// Runs `f(rank)` on `parts` threads, each as its group's member, aborting on an error.
    fn on_parts<R: Send>(parts: usize, f: impl Fn(usize) -> Result<R> + Sync) -> Vec<Result<R>> {
        let group = Group::new(parts);
        std::thread::scope(|s| {
            let handles: Vec<_> = (0..parts)
                .map(|rank| {
                    let (group, f) = (&group, &f);
                    s.spawn(move || {
                        let r = as_member(group.member(rank), || f(rank));
                        if r.is_err() {
                            group.abort();
                        }
                        r
                    })
                })
                .collect();
            handles.into_iter().map(|h| h.join().unwrap()).collect()
        })
    }

    #[test]
    fn every_part_gets_the_sum_round_after_round() {
        let out = on_parts(3, |rank| {
            let me = current().unwrap();
            let mut got = Vec::new();
            for round in 0..20 {
                let x = Tensor::new(&[rank as f32, (round * 10 + rank) as f32], &Device::Cpu)?;
                got.push(me.all_reduce_sum(&x)?.to_vec1::<f32>()?);
            }
            Ok(got)
        });
        for r in out {
            let got = r.unwrap();
            for (round, v) in got.iter().enumerate() {
                assert_eq!(v, &[3.0, (30 * round + 3) as f32]);
            }
        }
    }

    /// `L = sum_p w_p * (sum_q x_q)^2 / 2`, split so that part p computes its own term: the
    /// gradient to `x_p` is `(sum_p w_p) * (sum_q x_q)` on every part, as by hand.
    #[test]
    fn the_gradient_is_the_sum_of_the_parts_gradients() {
        let xs = [1.5f64, -0.25, 2.0];
        let ws = [0.5f64, 2.0, -1.0];
        let out = on_parts(3, |rank| {
            let x = Var::new(&[xs[rank]], &Device::Cpu)?;
            let total = current().unwrap().all_reduce_sum(x.as_tensor())?;
            let loss = (total.sqr()? * (ws[rank] / 2.0))?.sum_all()?;
            let grads = loss.backward()?;
            Ok(grads.get(x.as_tensor()).unwrap().to_vec1::<f64>()?[0])
        });
        let want = ws.iter().sum::<f64>() * xs.iter().sum::<f64>();
        for r in out {
            assert!((r.unwrap() - want).abs() < 1e-12);
        }
    }

    #[test]
    fn a_failing_part_releases_the_others() {
        let out = on_parts(2, |rank| {
            if rank == 1 {
                bail!("part 1 gives up");
            }
            let x = Tensor::new(&[1f32], &Device::Cpu)?;
            current().unwrap().all_reduce_sum(&x)
        });
        assert!(out[0]
            .as_ref()
            .unwrap_err()
            .to_string()
            .contains("another part"));
        assert!(out[1]
            .as_ref()
            .unwrap_err()
            .to_string()
            .contains("gives up"));
    }

    #[test]
    fn mismatched_shapes_are_an_error_on_every_part() {
        let out = on_parts(2, |rank| {
            let x = Tensor::zeros(rank + 1, candle_core::DType::F32, &Device::Cpu)?;
            current().unwrap().all_reduce_sum(&x)
        });
        for r in out {
            assert!(r.is_err());
        }
    }

    #[test]
    fn outside_a_group_there_is_no_member() {
        assert!(current().is_none());
        let group = Group::new(1);
        let inside = as_member(group.member(0), || current().map(|m| m.rank()));
        assert_eq!(inside, Some(0));
        assert!(current().is_none());
    }
}
