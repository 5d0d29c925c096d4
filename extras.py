"""Optional dependency groups: what each part of the package needs beyond the core install, and one
clear error naming the extra to install when a piece is missing.

The core install (``pip install spatialvla``) is what the Hub remote code needs: torch, transformers,
safetensors, huggingface-hub, tokenizers, numpy, scipy, pillow. The extras add:

=========== ======================================================= =====================================
extra       modules                                                 used by
=========== ======================================================= =====================================
``train``   datasets, peft, accelerate, pyarrow, av, tqdm           ``spatialvla.train`` (datasets, stats,
                                                                    pre-training, fine-tuning, merging)
``plot``    matplotlib                                              grid / statistics / learning-curve plots
``sim``     metaworld, mujoco, gymnasium (+ ``train``)              ``spatialvla.sim``, ``spatialvla-demo``
``serve``   websockets, msgpack                                     ``spatialvla.serve``
``test``    pytest, hypothesis, ruff (+ ``train``, ``plot``,        the test suite
            ``serve``)
=========== ======================================================= =====================================
"""

from __future__ import annotations

from importlib.util import find_spec

EXTRAS: dict[str, tuple[str, ...]] = {
    "train": ("datasets", "peft", "accelerate", "pyarrow", "av", "tqdm"),
    "plot": ("matplotlib",),
    "sim": ("metaworld", "mujoco", "gymnasium"),
    "serve": ("websockets", "msgpack"),
}


def missing_modules(extra: str) -> list[str]:
    """The modules of ``extra`` that cannot be imported here."""
    if extra not in EXTRAS:
        raise ValueError(f"unknown extra {extra!r}; extras: {sorted(EXTRAS)}")
    return [m for m in EXTRAS[extra] if find_spec(m) is None]


def require_extra(extra: str, what: str) -> None:
    """Raise ImportError naming ``extra`` when any of its modules is missing (``what`` = who needs it)."""
    missing = missing_modules(extra)
    if missing:
        raise ImportError(
            f"{what} needs the [{extra}] extra (missing: {', '.join(missing)}): pip install 'spatialvla[{extra}]' "
            f"(in a clone: pip install -e '.[{extra}]')"
        )
