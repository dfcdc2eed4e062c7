"""Training: the three stages' objectives, one loop, multi-process setup and checkpoint loading.

* :mod:`eva_lab.train.stages` -- Stage 1/2/3 objectives (paper Sec. 3, Alg. 1).
* :mod:`eva_lab.train.variants` -- the variant tokens a checkpoint trains under (paper Sec. 4.3 and beyond).
* :mod:`eva_lab.train.raw_features` -- the raw-features ablation's current-state source (paper Sec. 4.3).
* :mod:`eva_lab.train.loop` -- AdamW, warmup + cosine, bf16 autocast, clipping, DDP, resume.
* :mod:`eva_lab.train.distributed` -- ``torchrun`` environment and rank-offset seeds.
* :mod:`eva_lab.train.load` -- ``load_eva(run_dir, name)`` for evaluation, probes and dashboards.
* :mod:`eva_lab.train.pipeline` -- ``train_checkpoint(run, stage, ...)``: one stage of a run, as a library call.
* :mod:`eva_lab.train.recipe` -- a call's recipe, and the finished checkpoints it keeps or builds on.
* :mod:`eva_lab.train.training_data` -- what a stage trains on: sampler, normaliser, a variant's extra data.
* :mod:`eva_lab.train.cli` -- the ``eva-lab train`` command (prints what ``train_checkpoint`` returns).
"""
