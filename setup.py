"""Build hook: the hot path compiled with mypyc when it can be, pure Python when not.

The modules below are the control thread's tick (controllers, sequence, safety,
supervisor) and the simulated plant.  mypyc turns the same, type-checked sources
into C extensions that shadow the ``.py`` files; the results are bit for bit the
ones of the pure-Python modules (tests/test_compiled.py).  No compiler, or
``GRIPD_PURE_PYTHON=1`` at install time, and the package installs pure Python.
See docs/control.md, section 11.
"""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

from setuptools import setup
from setuptools.command.build_ext import build_ext

ROOT = Path(__file__).resolve().parent
#: (package path inside gripd, file in this repository)
COMPILED = (
    ("control/arm_model.py", "gripd/control/arm_model.py"),
    ("control/compensator.py", "gripd/control/compensator.py"),
    ("control/references.py", "gripd/control/references.py"),
    ("control/impact.py", "gripd/control/impact.py"),
    ("control/core.py", "gripd/control/core.py"),
    ("control/sequence.py", "gripd/control/sequence.py"),
    ("safety.py", "gripd/safety.py"),
    ("supervisor.py", "gripd/supervisor.py"),
    ("ring.py", "gripd/ring.py"),
    ("sim/rig.py", "sim/rig.py"),
    ("drivers/base.py", "drivers/base.py"),
    ("drivers/calibration.py", "drivers/calibration.py"),
    ("drivers/sim.py", "drivers/sim.py"),
)


class OptionalBuildExt(build_ext):
    """A failed compile is a warning: the pure-Python modules serve."""

    def run(self) -> None:
        try:
            super().run()
        except Exception as exc:  # no compiler, missing headers: fall back
            print(
                f"gripd: compiled kernels not built ({exc}); running pure Python", file=sys.stderr
            )

    def build_extension(self, ext) -> None:  # type: ignore[no-untyped-def]
        try:
            super().build_extension(ext)
        except Exception as exc:
            print(f"gripd: {ext.name} not compiled ({exc}); pure Python", file=sys.stderr)


def _ext_modules() -> list[object]:
    if os.environ.get("GRIPD_PURE_PYTHON"):
        return []
    if any(cmd in sys.argv for cmd in ("dist_info", "egg_info", "sdist")):
        return []  # metadata only: nothing to compile
    try:
        from mypyc.build import mypycify
    except ImportError:
        return []
    # mypyc names modules after their path: compile from a tree shaped like the
    # installed package (drivers/ and sim/ ship as gripd.drivers and gripd.sim)
    tree = Path(tempfile.mkdtemp(prefix="gripd-mypyc-"))
    pkg = tree / "gripd"
    for sub in ("", "control", "sim", "drivers"):
        (pkg / sub).mkdir(parents=True, exist_ok=True)
    for src in (ROOT / "gripd").glob("*.py"):
        (pkg / src.name).symlink_to(src)
    for name, where in (("control", "gripd/control"), ("sim", "sim"), ("drivers", "drivers")):
        for src in (ROOT / where).glob("*.py"):
            (pkg / name / src.name).symlink_to(src)
    # the project's mypy settings (strict, the untyped libraries), nothing else
    text = (ROOT / "pyproject.toml").read_text(encoding="utf-8")
    start = text.index("[tool.mypy]")
    end = text.index("\n[", text.index("[[tool.mypy.overrides]]")) + 1
    (tree / "mypy.toml").write_text(text[start:end], encoding="utf-8")
    cwd = os.getcwd()
    os.chdir(tree)
    try:
        return list(
            mypycify(
                ["--config-file", "mypy.toml", *(f"gripd/{name}" for name, _ in COMPILED)],
                opt_level="3",
                group_name="gripd_kernels",
                target_dir=str(tree / "build"),
                strict_dunder_typing=False,
            )
        )
    except (Exception, SystemExit) as exc:  # mypyc exits on a type error: all pure
        print(f"gripd: mypyc failed ({exc!r}); running pure Python", file=sys.stderr)
        return []
    finally:
        os.chdir(cwd)


setup(ext_modules=_ext_modules(), cmdclass={"build_ext": OptionalBuildExt})
