"""Training W2-VLA on LeRobot v3 datasets (``w2vla-train``).

    w2vla-train --preset tiny --dataset /tmp/w2vla-demo-ds --out /tmp/w2vla-run --steps 50 --warmup 5

Modules: :mod:`~w2vla_core.train.trainer` (the Accelerate loop, checkpoints, resume), :mod:`~w2vla_core.train.cli`
(the command line), :mod:`~w2vla_core.train.optim` (parameter groups, AdamW, warmup + cosine),
:mod:`~w2vla_core.train.sampler` (rank-sharded resumable batches), :mod:`~w2vla_core.train.eval` (wrist predictor
vs copy-the-current-latent). Nothing heavy is imported here.
"""
