"""Optional dependency groups: what each part of the package needs beyond the core install, and one
clear error naming the extra to install when a piece is missing.

The core install (``pip install spatialvla``) is what the Hub remote code needs: torch, transformers,
safetensors, huggingface-hub, tokenizers, numpy, scipy, pillow. The extras add:

=========== ======================================================= =====================================
extra       modules                                                 used by
=========== ======================================================= =====================================
``data``    pyarrow, av, datasets                                   ``spatialvla.lerobot_io`` (LeRobot
                                                                    v3.0 datasets: write, read, videos)
``train``   peft, accelerate, tqdm (+ ``data``)                     ``spatialvla.train`` (statistics,
                                                                    pre-training, fine-tuning, merging)
``plot``    matplotlib                                              grid / statistics / learning-curve plots
``sim``     metaworld, mujoco, gymnasium, tqdm (+ ``data``)         ``spatialvla.sim``, ``spatialvla-demo``
``serve``   websockets, msgpack                                     ``spatialvla.serve``
``test``    pytest, hypothesis, ruff (+ ``train``, ``plot``,        the test suite
            ``serve``)
=========== ======================================================= =====================================

``sim`` needs ``data`` (it writes datasets and videos), not ``train``.
"""

from __future__ import annotations

from importlib.util import find_spec

#: the modules each extra adds itself
EXTRAS: dict[str, tuple[str, ...]] = {
    "data": ("pyarrow", "av", "datasets"),
    "train": ("peft", "accelerate", "tqdm"),
    "plot": ("matplotlib",),
    "sim": ("metaworld", "mujoco", "gymnasium", "tqdm"),
    "serve": ("websockets", "msgpack"),
}
#: the extras an extra installs along with its own modules (pyproject: ``spatialvla[data]``)
INCLUDES: dict[str, tuple[str, ...]] = {"train": ("data",), "sim": ("data",)}


def extra_modules(extra: str) -> list[str]:
    """Every module ``extra`` provides: its own and those of the extras it includes."""
    if extra not in EXTRAS:
        raise ValueError(f"unknown extra {extra!r}; extras: {sorted(EXTRAS)}")
    included = [m for inner in INCLUDES.get(extra, ()) for m in extra_modules(inner)]
    return list(dict.fromkeys([*EXTRAS[extra], *included]))


def missing_modules(extra: str) -> list[str]:
    """The modules of ``extra`` (incl. the extras it includes) that cannot be imported here."""
    return [m for m in extra_modules(extra) if find_spec(m) is None]


def require_extra(extra: str, what: str) -> None:
    """Raise ImportError naming ``extra`` when any of its modules is missing (``what`` = who needs it)."""
    missing = missing_modules(extra)
    if missing:
        raise ImportError(
            f"{what} needs the [{extra}] extra (missing: {', '.join(missing)}): pip install 'spatialvla[{extra}]' "
            f"(in a clone: pip install -e '.[{extra}]')"
        )
