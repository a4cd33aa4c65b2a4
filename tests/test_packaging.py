"""The package as users install it: a wheel named `amr`, its default bundle inside, no torch."""

import re
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "bunny"


def _declared_packages() -> tuple[list[str], dict[str, str]]:
    setuptools = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    return setuptools["packages"], setuptools["package-dir"]


def test_every_package_folder_is_declared_under_the_import_name_amr():
    packages, package_dir = _declared_packages()
    found = set()
    for name, folder in package_dir.items():
        for init in (ROOT / folder).rglob("__init__.py"):
            relative = init.parent.relative_to(ROOT / folder)
            found.add(".".join([name, *relative.parts]))
    assert found == set(packages), f"undeclared: {sorted(found - set(packages))}, missing: {sorted(set(packages) - found)}"
    assert all(p == "amr" or p.startswith("amr.") for p in packages)


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(out), str(ROOT)],
                   check=True, timeout=600)
    (built,) = out.glob("amr_registration-*.whl")
    return built


def test_the_wheel_installs_amr_alone_with_its_default_bundle(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    top_level = {n.split("/")[0] for n in names if not n.split("/")[0].endswith((".dist-info", ".data"))}
    assert top_level == {"amr"}
    assert "amr/models/indoor/manifest.json" in names and "amr/models/indoor/bundle.sha256" in names
    assert not any(n.endswith(".pt") for n in names)  # torch checkpoints stay in the repository


def test_a_fresh_venv_from_the_wheel_registers_the_bunny_without_torch(wheel, tmp_path):
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    python = venv / "bin" / "python"
    # the runtime dependencies only: no extras, so no torch (and no open3d)
    subprocess.run([str(python), "-m", "pip", "install", "-q", str(wheel)], check=True, timeout=900)
    script = (
        "import importlib.util, sys, amr, numpy as np\n"
        "assert importlib.util.find_spec('torch') is None, 'torch was installed'\n"
        "assert 'site-packages' in amr.__file__, amr.__file__\n"
        "r = amr.register('a.npy', 'b.npy', voxel_size=0.002)\n"
        "truth = np.loadtxt('truth.txt')\n"
        "angle = np.degrees(np.arccos(np.clip((np.trace(r.rotation.T @ truth[:3, :3]) - 1) / 2, -1, 1)))\n"
        "print(f'{angle:.3f} {np.linalg.norm(r.translation - truth[:3, 3]):.5f} {r.registered}')\n"
    )
    work = tmp_path / "work"  # not the checkout: nothing of the repository is on sys.path
    work.mkdir()
    for name, target in (("source.npy", "a.npy"), ("target.npy", "b.npy"), ("T_target_source.txt", "truth.txt")):
        (work / target).write_bytes((EXAMPLE / name).read_bytes())
    done = subprocess.run([str(python), "-I", "-c", script], cwd=work, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    angle, offset, registered = done.stdout.split()
    assert float(angle) < 5.0 and float(offset) < 0.01 and registered == "True"  # the bunny is ~0.15 m across
    assert not re.search(r"\btorch\b", done.stderr)
