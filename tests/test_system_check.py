"""tools/check_system.sh, which `make setup` runs before it builds .venv: the system packages
that pip cannot install (EGL / GL / GLES loaders, Mesa's software driver, python3's venv)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "tools" / "check_system.sh"
LIBS = ("libEGL.so.1", "libGL.so.1", "libGLESv2.so.2")


def _ldconfig_lines(libs) -> str:
    """`ldconfig -p`'s format: a header line, then one indented line per library."""
    lines = [f"{len(libs) + 1} libs found in cache `/etc/ld.so.cache'"]
    lines += [f"\t{lib} (libc6,x86-64) => /lib/x86_64-linux-gnu/{lib}" for lib in libs]
    lines.append("\tlibc.so.6 (libc6,x86-64) => /lib/x86_64-linux-gnu/libc.so.6")
    return "\n".join(lines) + "\n"


def _run(tmp_path, libs, dri=True, python=sys.executable):
    ld = tmp_path / "ldconfig.txt"
    ld.write_text(_ldconfig_lines(libs))
    dri_dir = tmp_path / "dri"
    dri_dir.mkdir(exist_ok=True)
    if dri:
        (dri_dir / "swrast_dri.so").write_bytes(b"")
    env = {**os.environ, "CFGDP_LDCONFIG_OUTPUT": str(ld), "CFGDP_DRI_DIRS": str(dri_dir), "PYTHON": python}
    env.pop("CFGDP_SKIP_SYSTEM_CHECK", None)
    return subprocess.run(["bash", str(SCRIPT)], env=env, capture_output=True, text=True)


def _ci_apt_packages() -> list[str]:
    m = re.search(r"apt-get install -y -qq ([a-z0-9 .+-]+?)\s*>", (ROOT / ".ci" / "run").read_text())
    assert m, ".ci/run installs no EGL packages"
    return m.group(1).split()


def test_all_present_passes(tmp_path):
    r = _run(tmp_path, LIBS)
    assert r.returncode == 0, r.stderr
    assert r.stderr == ""


def test_missing_egl_prints_the_apt_line_of_ci_and_stops(tmp_path):
    r = _run(tmp_path, [lib for lib in LIBS if lib != "libEGL.so.1"])
    assert r.returncode == 2
    assert "libEGL.so.1" in r.stderr and "libGL.so.1" not in r.stderr.split("Install")[0]
    apt = [line.strip() for line in r.stderr.splitlines() if "apt-get install" in line]
    assert apt == ["sudo apt-get install -y " + " ".join(_ci_apt_packages())]


def test_the_egl_library_of_a_different_name_does_not_count(tmp_path):
    # libEGL_mesa.so.0 is the vendor library, not the loader MuJoCo opens
    r = _run(tmp_path, ["libEGL_mesa.so.0", "libGL.so.1", "libGLESv2.so.2"])
    assert r.returncode == 2 and "libEGL.so.1" in r.stderr


def test_missing_mesa_driver_stops(tmp_path):
    r = _run(tmp_path, LIBS, dri=False)
    assert r.returncode == 2 and "swrast_dri.so" in r.stderr and "libgl1-mesa-dri" in r.stderr


def test_missing_venv_module_adds_python3_venv(tmp_path):
    r = _run(tmp_path, LIBS, python="/bin/false")
    assert r.returncode == 2
    assert [line.strip() for line in r.stderr.splitlines() if "apt-get" in line] == ["sudo apt-get install -y python3-venv"]
    r = _run(tmp_path, [], python="/bin/false")
    assert "sudo apt-get install -y " + " ".join(_ci_apt_packages()) + " python3-venv" in r.stderr


def test_passes_on_this_machine():
    env = {k: v for k, v in os.environ.items() if not k.startswith("CFGDP_")}
    r = subprocess.run(["bash", str(SCRIPT)], env={**env, "PYTHON": sys.executable}, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_make_setup_runs_the_check_before_the_venv():
    # the venv's rule has the check as a prerequisite, and the check is the script
    r = subprocess.run(["make", "-n", "-B", "-C", str(ROOT), ".venv/.installed"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    check = next(i for i, line in enumerate(lines) if "tools/check_system.sh" in line)
    venv = next(i for i, line in enumerate(lines) if "-m venv" in line)
    assert check < venv
