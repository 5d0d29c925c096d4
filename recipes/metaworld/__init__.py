"""Reproduce the shipped MetaWorld policy (``examples/metaworld_policy``) from nothing, on a CPU.

    python -m recipes.metaworld --workdir runs/metaworld

Stages (each resumable; re-running the command continues where it stopped), one module each:

1. ``collect`` (``collect.py``): scripted-expert demos with ``spatialvla-collect`` (train split of seed 0).
2. ``train`` (``train.py``): ``spatialvla.train.pretrain --preset metaworld`` from scratch, one run per
   training seed (``--seeds``; the shipped recipe has one, seed 0) side by side,
   ``--resume_from_checkpoint last``; ``recipe.json`` records the recipe and the machines (``records.py``).
3. ``curve`` (``select.py``): every seed's checkpoints at multiples of ``--curve-every`` steps, plus the
   uniform weight average of its last ``--average-last`` saved checkpoints
   (``spatialvla.train.checkpoints.average_checkpoints``), closed-loop on held-out configurations of seed 1
   (``--curve-episodes`` per task). Seed 1 is the validation seed: the shipped candidate is chosen on it
   among all seeds' candidates (most tasks at >= 80%, then the higher mean success, then the later step;
   ``curve/selection.json``), so selection never looks at the final test configurations.
4. ``final`` (``evaluate.py``): the chosen candidate on ``--final-episodes`` held-out configurations of
   seed 0, the vision check (``--blank-image``) on reach and push, the chunk-execution comparison, and the
   last plain checkpoint on the same episodes (what the run gives without selection);
   ``final/summary.md`` compares them on the same first episodes (``report.py``).
5. ``export`` (``export.py``): the Hub folder (model, processor, remote code, ``metaworld.json`` camera,
   ``results.json``, ``learning_curve.png``) with the model card ``spatialvla.hub.metaworld_card`` renders
   from the run's measured files (``--card-limitations``, ``--card-note``: the run's own card text).

``cli.py`` holds the command line. The budget measured on the 2-core development machine is in the
shipped model card (``examples/metaworld_policy/README.md``).
"""
