//! Data-parallel training steps on a CPU.
//!
//! Why: one model spread over a machine's cores runs most of a step's small operations on
//! one core while the others wait (libtorch splits an elementwise operation only above some
//! 32 000 elements, and a small matrix product hardly splits at all). Here a step's batch is
//! cut into one share of rows per core; each share's forward and backward pass runs on its
//! own thread, on a replica of the model with libtorch on one thread, and the shares'
//! gradients are summed, in share order, into the trained model's before its optimisers
//! step. Each share's losses are scaled so that the shares' sum is the whole batch's mean:
//! the same gradient as one pass over the batch, rounded differently (a seed and a replica
//! count fix a run). With one share nothing is scaled and a step is exactly the
//! single-model one.

use std::panic::AssertUnwindSafe;
use std::sync::mpsc;
use std::thread;

use backbone::{Model, Observation};
use tch::{Kind, Tensor};

/// One share of a step's batch: its rows' inputs and targets, and which heads they train.
pub struct Share {
    pub obs: Observation,
    /// `[n, H, A]` normalised action targets.
    pub target: Tensor,
    /// `[n, N]` progress labels, for a model with a progress head.
    pub labels: Option<Tensor>,
    /// `(head, rows)`: a run of rows per head, in row order.
    pub parts: Vec<(usize, i64)>,
    /// Rows in the whole batch.
    pub batch_rows: i64,
    /// Whether the whole batch trains one head (the loss is then a plain mean).
    pub one_head: bool,
}

impl Share {
    pub fn rows(&self) -> i64 {
        self.parts.iter().map(|(_, n)| n).sum()
    }
}

/// Cut a batch's runs of rows `(head, rows)` into `shares` contiguous shares of the rows in
/// order, as even as they come (sizes differ by at most one; none is empty). Each share
/// keeps its rows' runs, so a run cut in two trains its head in both shares.
pub fn cut<T: Copy>(parts: &[(usize, Vec<T>)], shares: usize) -> Vec<Vec<(usize, Vec<T>)>> {
    let rows: Vec<(usize, T)> = parts
        .iter()
        .flat_map(|(head, rows)| rows.iter().map(move |&r| (*head, r)))
        .collect();
    let shares = shares.clamp(1, rows.len().max(1));
    let (size, extra) = (rows.len() / shares, rows.len() % shares);
    let mut out = Vec::with_capacity(shares);
    let mut start = 0;
    for s in 0..shares {
        let end = start + size + usize::from(s < extra);
        let mut runs: Vec<(usize, Vec<T>)> = Vec::new();
        for &(head, row) in &rows[start..end] {
            match runs.last_mut() {
                Some((h, run)) if *h == head => run.push(row),
                _ => runs.push((head, vec![row])),
            }
        }
        out.push(runs);
        start = end;
    }
    out
}

/// A step's batch, its runs of rows `(head, rows)`, cut into `n` shares ([`cut`]); `take`
/// gives a share's inputs, action targets and progress labels from its rows' indices.
pub fn shares_of(
    parts: &[(usize, Vec<i64>)],
    n: usize,
    mut take: impl FnMut(&Tensor) -> (Observation, Tensor, Option<Tensor>),
) -> Vec<Share> {
    let batch_rows = parts.iter().map(|(_, r)| r.len() as i64).sum();
    cut(parts, n)
        .into_iter()
        .map(|runs| {
            let rows: Vec<i64> = runs.iter().flat_map(|(_, r)| r.iter().copied()).collect();
            let (obs, target, labels) = take(&Tensor::from_slice(&rows));
            Share {
                obs,
                target,
                labels,
                parts: runs.iter().map(|(h, r)| (*h, r.len() as i64)).collect(),
                batch_rows,
                one_head: parts.len() == 1,
            }
        })
        .collect()
}

/// How many shares a step on `device` is cut into when `wanted` are asked for: on a CPU
/// that many (at least one), elsewhere one (a GPU runs the whole batch at once).
pub fn replicas_on(device: tch::Device, wanted: usize) -> usize {
    if device == tch::Device::Cpu {
        wanted.max(1)
    } else {
        1
    }
}

/// A share's action and progress losses, scaled so that the shares' sum is the batch's
/// mean (unscaled when the share is the whole batch). `weights` `[1, H, 1]` weigh a chunk's
/// steps ([`chunk_weights`](super::chunk_weights)).
pub fn share_losses(model: &Model, share: &Share, weights: &Tensor) -> (Tensor, Tensor) {
    let device = model.device();
    let rows = share.rows();
    let whole = rows == share.batch_rows;
    let part_of_batch = |loss: Tensor| {
        if whole {
            loss
        } else {
            loss * (rows as f64 / share.batch_rows as f64)
        }
    };
    let readouts = model.backbone.module.forward(&share.obs);
    // One head keeps the plain mean: the same arithmetic as before mixed batches, so those
    // runs still give their shipped weights bit for bit.
    let action = if let (true, [(head, _)]) = (share.one_head, share.parts.as_slice()) {
        let pred = model.heads[*head].1.module.forward(&readouts);
        part_of_batch(((pred - &share.target).abs() * weights).mean(Kind::Float))
    } else {
        // Each head sees its own rows; the sum over heads, divided by the whole batch, is
        // the batch's mean loss.
        let mut offset = 0;
        let mut sum = Tensor::zeros([], (Kind::Float, device));
        for (head, n) in &share.parts {
            let pred = model.heads[*head]
                .1
                .module
                .forward(&readouts.narrow(0, offset, *n));
            let err = (pred - share.target.narrow(0, offset, *n)).abs() * weights;
            sum += err.sum(Kind::Float);
            offset += n;
        }
        let (_, h, a) = share.target.size3().expect("[n, H, A] targets");
        sum / (share.batch_rows * h * a) as f64
    };
    let progress = match (&model.progress, &share.labels) {
        (Some(p), Some(labels)) => part_of_batch(
            (p.module.forward(&readouts) - labels)
                .abs()
                .mean(Kind::Float),
        ),
        _ => Tensor::zeros([], (Kind::Float, device)),
    };
    (action, progress)
}

/// Every parameter of `model`, part by part and by name within a part: the order in which a
/// model and its replicas are paired.
fn parameters(model: &Model) -> Vec<Tensor> {
    let mut out = Vec::new();
    for (_, vs) in model.named_parts() {
        let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        out.extend(vars.into_iter().map(|(_, t)| t));
    }
    out
}

/// The action and progress losses of a share, or what stopped its thread.
type Done = Result<(f64, f64), String>;

/// A replica on its own thread, taking shares and leaving their gradients in its
/// parameters.
struct Worker {
    shares: Option<mpsc::Sender<Share>>,
    done: mpsc::Receiver<Done>,
    /// The replica's parameters, in [`parameters`] order (the same storage its thread uses;
    /// touched only between a share's result and the next share).
    params: Vec<Tensor>,
    thread: Option<thread::JoinHandle<()>>,
}

/// The replicas of a model being trained, each on its own thread; the first share of every
/// step runs on the calling thread, on the model itself.
pub struct DataParallel {
    workers: Vec<Worker>,
    /// The trained model's parameters, in [`parameters`] order.
    params: Vec<Tensor>,
    weights: Tensor,
    /// libtorch's threads before, given back when this is dropped.
    threads: i32,
}

impl DataParallel {
    /// `replicas` shares a step on a CPU (at least one: the model itself; see
    /// [`replicas_on`]), libtorch on one thread each while this lives. `model` must not
    /// change layout meanwhile.
    pub fn new(model: &Model, replicas: usize, weights: &Tensor) -> DataParallel {
        let replicas = replicas_on(model.device(), replicas);
        let threads = tch::get_num_threads();
        if replicas > 1 {
            // Each share's thread is one core's worth; libtorch's own pool would
            // oversubscribe them.
            tch::set_num_threads(1);
        }
        let workers = (1..replicas)
            .map(|i| {
                let replica = model.replica();
                let params: Vec<Tensor> = parameters(&replica)
                    .iter()
                    .map(Tensor::shallow_clone)
                    .collect();
                let weights = weights.copy();
                let (share_tx, share_rx) = mpsc::channel::<Share>();
                let (done_tx, done_rx) = mpsc::channel::<Done>();
                let thread = thread::Builder::new()
                    .name(format!("train-replica-{i}"))
                    .spawn(move || {
                        let mut own = parameters(&replica);
                        for share in share_rx {
                            let run = std::panic::catch_unwind(AssertUnwindSafe(|| {
                                for p in own.iter_mut() {
                                    p.zero_grad();
                                }
                                backward(&replica, &share, &weights)
                            }));
                            let done = run.map_err(|e| {
                                e.downcast_ref::<String>()
                                    .cloned()
                                    .or_else(|| e.downcast_ref::<&str>().map(|s| s.to_string()))
                                    .unwrap_or_else(|| "a panic".into())
                            });
                            if done_tx.send(done).is_err() {
                                break;
                            }
                        }
                    })
                    .expect("a training replica's thread starts");
                Worker {
                    shares: Some(share_tx),
                    done: done_rx,
                    params,
                    thread: Some(thread),
                }
            })
            .collect();
        let params = parameters(model);
        if replicas > 1 {
            // Every trained parameter gets a gradient (zeros) now, since a head that only a
            // later share of a step trains has its replica's gradient added to the model's,
            // and there must be one to add to.
            let mut zero = Tensor::zeros([], (Kind::Float, model.device()));
            for p in params.iter().filter(|p| p.requires_grad()) {
                zero += (p * 0.0).sum(Kind::Float);
            }
            zero.backward();
        }
        DataParallel {
            workers,
            params,
            weights: weights.shallow_clone(),
            threads,
        }
    }

    /// How many shares a step is cut into.
    pub fn replicas(&self) -> usize {
        self.workers.len() + 1
    }

    /// Forward and backward of every share: the first on this thread into `model`'s
    /// gradients (zero them first), the others on the replicas; then every replica's
    /// gradients are added to `model`'s, in share order. Returns the batch's action and
    /// progress losses (the shares' sums).
    pub fn backward(&mut self, model: &Model, shares: Vec<Share>) -> anyhow::Result<(f64, f64)> {
        // A batch smaller than the replicas leaves the last ones out of the step.
        assert!(
            (1..=self.replicas()).contains(&shares.len()),
            "one share per replica at most"
        );
        let used = shares.len() - 1;
        let mut shares = shares.into_iter();
        let first = shares.next().expect("at least one share");
        for (worker, share) in self.workers.iter().zip(shares) {
            let sent = worker
                .shares
                .as_ref()
                .is_some_and(|tx| tx.send(share).is_ok());
            if !sent {
                anyhow::bail!("a training replica's thread has stopped");
            }
        }
        let (mut action, mut progress) = backward(model, &first, &self.weights);
        for (i, worker) in self.workers[..used].iter().enumerate() {
            let (a, p) = worker
                .done
                .recv()
                .map_err(|_| anyhow::anyhow!("training replica {} stopped", i + 1))?
                .map_err(|e| anyhow::anyhow!("training replica {} failed: {e}", i + 1))?;
            action += a;
            progress += p;
        }
        tch::no_grad(|| {
            for worker in &self.workers[..used] {
                for (mine, theirs) in self.params.iter().zip(&worker.params) {
                    let (mut g, theirs) = (mine.grad(), theirs.grad());
                    if g.defined() && theirs.defined() {
                        let _ = g.f_add_(&theirs);
                    }
                }
            }
        });
        Ok((action, progress))
    }

    /// Copy the trained model's weights into every replica (after its optimisers stepped;
    /// every replica, as the next step's may use one the last did not).
    pub fn sync(&mut self) {
        tch::no_grad(|| {
            for worker in &mut self.workers {
                for (mine, theirs) in self.params.iter().zip(worker.params.iter_mut()) {
                    theirs.copy_(mine);
                }
            }
        });
    }
}

impl Drop for DataParallel {
    fn drop(&mut self) {
        for worker in &mut self.workers {
            // Closing its queue ends the thread's loop.
            worker.shares.take();
            if let Some(t) = worker.thread.take() {
                let _ = t.join();
            }
        }
        tch::set_num_threads(self.threads);
    }
}

/// A share's losses, back-propagated into `model`'s gradients; their values.
fn backward(model: &Model, share: &Share, weights: &Tensor) -> (f64, f64) {
    let (action, progress) = share_losses(model, share, weights);
    (&action + &progress).backward();
    (action.double_value(&[]), progress.double_value(&[]))
}

#[cfg(test)]
mod tests {
    use super::*;
    use backbone::{ModelConfig, PolicyKind};

    /// Every gradient of `model`, in [`parameters`] order (zeros where none flowed).
    fn gradients(model: &Model) -> Vec<Tensor> {
        parameters(model)
            .iter()
            .map(|p| {
                let g = p.grad();
                if g.defined() {
                    g.copy()
                } else {
                    p.zeros_like()
                }
            })
            .collect()
    }

    /// The losses and gradients of one step over `parts` (a `(head, rows)` run per head,
    /// rows of 8 synthetic samples), cut into `replicas` shares.
    fn step(
        base: &Model,
        parts: &[(usize, Vec<i64>)],
        replicas: usize,
    ) -> ((f64, f64), Vec<Tensor>) {
        // A fresh copy, with no gradients yet: a head that only a later share trains must
        // still get its gradient.
        let model = &base.replica();
        tch::manual_seed(7);
        let cfg = &model.config;
        let obs = Observation::synthetic(cfg, 8);
        let target = Tensor::randn(
            [8, cfg.chunk_len, cfg.action_dim],
            (Kind::Float, tch::Device::Cpu),
        );
        let labels = Tensor::rand([8, 4], (Kind::Float, tch::Device::Cpu));
        let weights = super::super::chunk_weights(cfg.chunk_len, Some(20.0));
        let shares = shares_of(parts, replicas, |idx| {
            let rows = |t: &Tensor| t.index_select(0, idx);
            (obs.index_select(idx), rows(&target), Some(rows(&labels)))
        });
        let mut parallel = DataParallel::new(model, replicas, &weights);
        let losses = parallel.backward(model, shares).unwrap();
        (losses, gradients(model))
    }

    #[test]
    fn shares_give_the_whole_batchs_losses_and_gradients_and_repeat_exactly() {
        tch::manual_seed(0);
        let skills = ["flip", "pick", "pack", "push"].map(String::from).to_vec();
        let mut model = Model::new(
            ModelConfig::small(),
            PolicyKind::Must,
            skills,
            tch::Device::Cpu,
        );
        model.backbone.module.set_channels_last(true);
        let alternating = vec![(1, (0..8).collect::<Vec<i64>>())];
        let mixed = vec![(0, vec![0, 1, 2]), (2, vec![3, 4, 5, 6]), (3, vec![7])];
        for parts in [alternating, mixed] {
            let (whole, g1) = step(&model, &parts, 1);
            for replicas in [2, 3] {
                let (split, g) = step(&model, &parts, replicas);
                assert!((whole.0 - split.0).abs() < 1e-6 && (whole.1 - split.1).abs() < 1e-6);
                let mut flowed = 0;
                for (a, b) in g1.iter().zip(&g) {
                    let scale = a.abs().max().double_value(&[]).max(1e-6);
                    let diff = (a - b).abs().max().double_value(&[]);
                    assert!(diff <= 1e-4 * scale, "{replicas} shares: {diff} of {scale}");
                    flowed += usize::from(scale > 1e-6);
                }
                assert!(flowed > 10, "gradients flowed into {flowed} parameters");
                // The same shares again: the same numbers, bit for bit.
                let (again, g2) = step(&model, &parts, replicas);
                assert_eq!(split, again);
                assert!(g.iter().zip(&g2).all(|(a, b)| a.equal(b)));
            }
        }
        // A batch of one row on two replicas: one share, the whole batch's step exactly (on
        // as many libtorch threads: the data-parallel steps run on one).
        tch::set_num_threads(1);
        let one = vec![(2, vec![5])];
        let ((whole, g1), (split, g2)) = (step(&model, &one, 1), step(&model, &one, 2));
        assert_eq!(whole, split);
        assert!(g1.iter().zip(&g2).all(|(a, b)| a.equal(b)));
    }

    #[test]
    fn a_batch_is_cut_into_even_shares_that_keep_their_heads() {
        let parts = vec![(0, vec![1, 2, 3]), (2, vec![4, 5]), (1, vec![6, 7])];
        let shares = cut(&parts, 2);
        assert_eq!(
            shares,
            vec![
                vec![(0, vec![1, 2, 3]), (2, vec![4])],
                vec![(2, vec![5]), (1, vec![6, 7])],
            ]
        );
        assert_eq!(cut(&parts, 1), vec![parts.clone()]);
        let sizes: Vec<usize> = cut(&parts, 3)
            .iter()
            .map(|s| s.iter().map(|(_, r)| r.len()).sum())
            .collect();
        assert_eq!(sizes, [3, 2, 2]);
        // More shares than rows: one row each.
        assert_eq!(cut(&[(0, vec![9, 8])], 5).len(), 2);
    }
}
