"""The paper's claims measured closed loop on MetaWorld, at the shipped policy's scale, on a CPU.

    python -m recipes.ablation --workdir runs/ablation

One command runs the whole study; every run and every evaluation is cached on disk, so re-running the
command continues where it stopped (``--resume_from_checkpoint last`` inside a training run), and each
finished evaluation is appended to ``results.jsonl`` as it comes. Order (the most informative first):

1. ``collect``: scripted-expert demos of the study's tasks in the shipped setup (corner4 camera,
   MetaWorld's 1 cm step), the shipped recipe (noise, seed, 128 px): ``recipes.metaworld.collect``.
2. ``grid`` runs, per seed: ``spatialvla.train.pretrain --preset metaworld`` with the same data, steps,
   batch and seed (the shipped command line, ``recipes.metaworld.train.train_argv``), varying one thing
   (``study.VARIANTS``): Gaussian adaptive grids (the paper's), uniform grids with the same token count,
   linear 256 bins per dimension (7 tokens per step), no Ego3D, and empirical-quantile grids. Each is
   evaluated on the same ``study.EPISODES`` held-out configurations per task.
3. ``adapt`` runs: a *new setup* (corner3 camera, a robot moving up to 1.5 cm per step instead of 1 cm, so
   the expert's action distribution changes shape) with few demos per task (``study.NEW_SETUP``);
   starting from the seed's Gaussian model, LoRA with spatial embedding adaptation (``--adapt_grids``),
   LoRA on the old grids, and a model trained from scratch on the few demos, all for the same steps.
4. ``report``: ``results.md`` (success per task with Wilson 95% intervals, the mean over tasks and seeds)
   and ``results.png`` (bars with the intervals), from every cached evaluation.

Modules: ``study.py`` (what is compared), ``runs.py`` (training and evaluation of one run),
``report.py`` (table, claims, plot), ``cli.py`` (the command line).

Budget per run: ``--steps`` (2,500 of batch 32 by default, about 17 minutes on the 2-core development
machine at 2.4 steps/s with 2 threads); the table records each run's training wall time, summed over
resumed invocations (``study_time.json`` in the run folder).
"""
