"""Reproducible pipelines built on the installed ``spatialvla`` package, run from a clone.

    python -m recipes.metaworld --workdir runs/metaworld    # the shipped MetaWorld policy
    python -m recipes.ablation --workdir runs/ablation      # the ablation study

``recipes/`` is not part of the wheel: it imports ``spatialvla`` (``pip install -e ".[sim,plot]"``) and
the command-line tools it drives (``spatialvla-collect``, ``spatialvla.train.pretrain``,
``spatialvla-eval``) run as subprocesses.
"""
