"""The package as a lab installs it: built with ``python -m build``, installed from the wheel
into a clean venv, imported from there, with complete metadata.

The build runs on a copy of ``clients/python`` (so it writes nothing into the tree and cannot
read anything beside it), without build isolation: the frontend and backend are the test venv's
(``build`` and ``setuptools``, pinned in ``tests/requirements.txt``), so the build needs no
download. It builds the sdist first and the wheel from the sdist, so a file missing from the
sdist fails too.

The clean venv has no pip of its own; the test venv's pip installs the wheel into it, with the
dependencies the wheel declares and nothing else, from the package index (or wherever pip's own
configuration points: ``PIP_INDEX_URL``, or ``PIP_NO_INDEX=1`` with ``PIP_FIND_LINKS`` for a
machine without the network). An import that needs an undeclared package fails there.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tarfile
import zipfile
from email.message import Message
from email.parser import Parser
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1]
REPO = PACKAGE.parents[1]

if sys.version_info < (3, 11):
    pytest.skip("the packaging test reads TOML with tomllib (3.11+)", allow_module_level=True)

import tomllib  # noqa: E402

from packaging.requirements import Requirement  # noqa: E402
from packaging.specifiers import SpecifierSet  # noqa: E402

# The classifiers PyPI accepts (tests/requirements.txt pins the list).
from trove_classifiers import classifiers as KNOWN_CLASSIFIERS  # noqa: E402


def _pyproject() -> dict[str, object]:
    with open(PACKAGE / "pyproject.toml", "rb") as f:
        project: dict[str, object] = tomllib.load(f)["project"]
    return project


def _workspace() -> dict[str, str]:
    with open(REPO / "Cargo.toml", "rb") as f:
        package: dict[str, str] = tomllib.load(f)["workspace"]["package"]
    return package


@pytest.fixture(scope="module")
def dist(tmp_path_factory: pytest.TempPathFactory) -> Path:
    work = tmp_path_factory.mktemp("pkg")
    source = work / "src"
    shutil.copytree(
        PACKAGE,
        source,
        ignore=shutil.ignore_patterns(
            "build", "dist", "*.egg-info", "__pycache__", ".mypy_cache", ".pytest_cache"
        ),
    )
    out = work / "dist"
    built = subprocess.run(
        [sys.executable, "-m", "build", "--no-isolation", "--outdir", str(out), str(source)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert built.returncode == 0, built.stdout + built.stderr
    return out


def _wheel(dist: Path) -> Path:
    (wheel,) = dist.glob("radiod_client-*-py3-none-any.whl")
    return wheel


def _metadata(dist: Path) -> Message:
    with zipfile.ZipFile(_wheel(dist)) as z:
        (name,) = [n for n in z.namelist() if n.endswith(".dist-info/METADATA")]
        return Parser().parsestr(z.read(name).decode())


def test_the_metadata_is_complete(dist: Path) -> None:
    meta = _metadata(dist)
    project = _pyproject()
    workspace = _workspace()
    assert meta["Name"] == "radiod-client"
    # Released with radiod: the same version and license as the workspace.
    assert meta["Version"] == workspace["version"] == project["version"]
    assert meta["License-Expression"] == workspace["license"] == "MIT OR Apache-2.0"
    assert tuple(int(p) for p in meta["Metadata-Version"].split(".")) >= (2, 4)
    assert meta["Summary"] and "radiod" in meta["Summary"]
    assert meta["Author"]
    assert meta["Requires-Python"] == ">=3.10"
    assert meta["Description-Content-Type"] == "text/markdown"
    readme = meta.get_payload()
    assert isinstance(readme, str)
    assert readme.strip() == (PACKAGE / "README.md").read_text().strip()

    # Exactly the declared dependencies, each with a floor (the stubs refuse an older runtime).
    requires = [Requirement(r) for r in meta.get_all("Requires-Dist") or []]
    runtime = {r.name: r for r in requires if r.marker is None}
    assert set(runtime) == {"grpcio", "protobuf"}
    declared = project["dependencies"]
    assert isinstance(declared, list)
    assert {str(r) for r in runtime.values()} == {str(Requirement(d)) for d in declared}
    assert all(any(s.operator == ">=" for s in r.specifier) for r in runtime.values())
    assert set(meta.get_all("Provides-Extra") or []) == {"typing", "test"}

    classifiers = meta.get_all("Classifier") or []
    assert set(classifiers) <= KNOWN_CLASSIFIERS, set(classifiers) - KNOWN_CLASSIFIERS
    assert "Typing :: Typed" in classifiers
    assert not [c for c in classifiers if c.startswith("License ::")], "PEP 639: license only"
    # The version classifiers are the minors Requires-Python admits, from its floor up.
    python = SpecifierSet(meta["Requires-Python"])
    version_prefix = "Programming Language :: Python :: 3."
    minors = [c.rsplit(" ", 1)[1] for c in classifiers if c.startswith(version_prefix)]
    assert minors and all(python.contains(f"{m}.0") for m in minors), minors
    assert "3.10" in minors
    assert f"{sys.version_info.major}.{sys.version_info.minor}" in minors


def test_the_wheel_holds_every_module_stub_and_marker(dist: Path) -> None:
    src = PACKAGE / "src"
    want = {
        p.relative_to(src).as_posix()
        for p in (src / "radiod_client").rglob("*")
        if p.is_file()
        and (p.suffix in (".py", ".pyi") or p.name == "py.typed")
        and "__pycache__" not in p.parts
    }
    with zipfile.ZipFile(_wheel(dist)) as z:
        got = {n for n in z.namelist() if n.startswith("radiod_client/")}
    assert want - got == set(), sorted(want - got)
    assert "radiod_client/py.typed" in got
    assert "radiod_client/_proto/radiod/v1/flight_pb2_grpc.pyi" in got
    (sdist,) = dist.glob("radiod_client-*.tar.gz")
    with tarfile.open(sdist) as t:
        names = {n.split("/", 1)[1] for n in t.getnames() if "/" in n}
    assert {"README.md", "pyproject.toml", "src/radiod_client/py.typed"} <= names


IMPORT_CHECK = """
import importlib, importlib.metadata, json, pkgutil, sys
import radiod_client, radiod_client.v1, radiod_client.aio, radiod_client.client
import radiod_client.testing
from radiod_client import Fleet, AsyncFleet, RadiodError, connect
import radiod_client._proto.radiod.v1 as g
mods = [m.name for m in pkgutil.iter_modules(g.__path__)]
for m in mods:
    importlib.import_module(g.__name__ + "." + m)
print(json.dumps({
    "file": radiod_client.__file__,
    "prefix": sys.prefix,
    "version": importlib.metadata.version("radiod-client"),
    "modules": len(mods),
}))
"""


def test_the_wheel_installs_into_a_clean_venv_and_imports(dist: Path, tmp_path: Path) -> None:
    venv = tmp_path / "venv"
    subprocess.run(
        [sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120
    )
    python = venv / "bin" / "python"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    installed = subprocess.run(
        [
            sys.executable, "-m", "pip", "--python", str(python), "install",
            "--disable-pip-version-check", "--no-input", "--only-binary=:all:", "-q",
            str(_wheel(dist)),
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert installed.returncode == 0, installed.stdout + installed.stderr
    check = subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(python), "check"],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert check.returncode == 0, check.stdout + check.stderr

    # -I: no PYTHONPATH, no user site, not the working directory; run from elsewhere too, so
    # nothing can come from the source tree.
    ran = subprocess.run(
        [str(python), "-I", "-c", IMPORT_CHECK],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env=env,
        timeout=120,
    )
    assert ran.returncode == 0, ran.stderr
    seen = json.loads(ran.stdout)
    assert Path(seen["file"]).is_relative_to(venv), seen
    assert seen["version"] == _pyproject()["version"]
    stubs = PACKAGE / "src/radiod_client/_proto/radiod/v1"
    assert seen["modules"] == len([p for p in stubs.glob("*.py") if p.name != "__init__.py"])
    assert (Path(seen["file"]).parent / "py.typed").is_file()
