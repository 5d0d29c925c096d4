"""Optional dependency groups: the error names the extra to install; pyproject's extras match extras.py."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import tomllib

from spatialvla import extras

ROOT = Path(__file__).resolve().parents[1]


def test_require_extra_names_the_extra_and_the_missing_modules(monkeypatch):
    monkeypatch.setitem(extras.EXTRAS, "plot", ("matplotlib", "no_such_module_xyz"))
    with pytest.raises(ImportError) as err:
        extras.require_extra("plot", "spatialvla-grids' grids.png")
    msg = str(err.value)
    assert (
        "[plot] extra" in msg
        and "missing: no_such_module_xyz" in msg
        and "pip install 'spatialvla[plot]'" in msg
    )
    assert "matplotlib" not in msg.split("missing:")[1]  # installed modules are not listed as missing
    with pytest.raises(ValueError, match="unknown extra 'gpu'"):
        extras.missing_modules("gpu")


def test_pyproject_extras_declare_every_module_of_extras_py():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    optional = project["optional-dependencies"]
    dist_of = {"av": "av", "pyarrow": "pyarrow", "msgpack": "msgpack", "matplotlib": "matplotlib"}
    for extra, modules in extras.EXTRAS.items():
        names = {re.split(r"[<>=\[ ]", req)[0].lower() for req in optional[extra]}
        for module in modules:
            assert dist_of.get(module, module) in names, (extra, module, names)
    core = {re.split(r"[<>=\[ ]", req)[0].lower() for req in project["dependencies"]}
    assert not core & {m for mods in extras.EXTRAS.values() for m in mods}  # the core stays lean
    assert "spatialvla[train,plot,serve]" in optional["test"]
    for extra, included in extras.INCLUDES.items():  # an included extra is installed along (pyproject)
        assert all(f"spatialvla[{inner}]" in optional[extra] for inner in included), (extra, included)
    # the simulator writes datasets and videos ([data]) and needs nothing of the training stack
    assert "spatialvla[data]" in optional["sim"] and not any("train" in req for req in optional["sim"])


def test_an_extra_checks_the_modules_of_the_extras_it_includes(monkeypatch):
    monkeypatch.setitem(extras.EXTRAS, "data", ("pyarrow", "no_such_data_module_xyz"))
    assert "no_such_data_module_xyz" in extras.missing_modules("sim")
    assert "no_such_data_module_xyz" in extras.missing_modules("train")
    assert "no_such_data_module_xyz" not in extras.missing_modules("serve")
    with pytest.raises(ImportError, match=r"\[sim\] extra \(missing: no_such_data_module_xyz\)"):
        extras.require_extra("sim", "spatialvla.sim")
