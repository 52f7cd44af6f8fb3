"""Build hook: compiles the optional native CPU kernels (``hlgauss_torch/native/kernels.c``).

The kernels are plain C with no dependency on torch or Python headers, loaded with ``ctypes``,
so one build works with every torch version. On x86-64 the file is compiled once per
micro-architecture level (baseline, AVX2 + FMA, AVX-512) and the loader picks the best one the
CPU supports at run time, so a wheel built on one machine never executes an unsupported
instruction on another.

Nothing here is required: without a C compiler (or with ``HLGAUSS_NO_NATIVE=1``) the build
prints a notice and produces a pure-Python package, which computes the same losses in PyTorch.
``python hatch_build.py`` compiles the kernels in place for a source checkout.
"""

from __future__ import annotations

import os
import platform
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

ROOT = Path(__file__).resolve().parent
NATIVE = ROOT / "hlgauss_torch" / "native"
SOURCE = NATIVE / "kernels.c"
FLAGS = [
    "-O3",
    "-std=gnu99",
    "-fPIC",
    "-shared",
    "-pthread",
    "-fno-math-errno",
    "-fno-trapping-math",
    "-ffp-contract=fast",
    "-fvisibility=hidden",
    "-Wall",
    "-Wno-psabi",
]
# (output name, extra flags); the baseline build must come first and always exists
X86_LEVELS = [("base", []), ("v3", ["-march=x86-64-v3"]), ("v4", ["-march=x86-64-v4"])]


def _compiler() -> str | None:
    for cc in (os.environ.get("CC"), sysconfig.get_config_var("CC"), "cc", "gcc", "clang"):
        if cc and shutil.which(cc.split()[0]):
            return cc
    return None


def build_native(out_dir: Path = NATIVE, verbose: bool = True) -> list[Path]:
    """Compiles every build this platform supports into ``out_dir``; returns the files made."""

    def say(msg: str) -> None:
        if verbose:
            print(f"hlgauss-torch native kernels: {msg}", file=sys.stderr)

    if os.environ.get("HLGAUSS_NO_NATIVE") == "1":
        say("skipped (HLGAUSS_NO_NATIVE=1); the pure-PyTorch path will be used")
        return []
    if os.name == "nt":
        say("not built on Windows; the pure-PyTorch path will be used")
        return []
    cc = _compiler()
    if cc is None:
        say("no C compiler found; the pure-PyTorch path will be used")
        return []
    machine = platform.machine().lower()
    levels = X86_LEVELS if machine in ("x86_64", "amd64") else [("base", [])]
    made: list[Path] = []
    for name, extra in levels:
        out = out_dir / f"_kernels_{name}.so"
        # built beside and renamed over the old file, so a process that has the old build
        # loaded keeps its (unlinked) copy intact
        tmp = out.with_suffix(".so.tmp")
        cmd = [*cc.split(), *FLAGS, *extra, str(SOURCE), "-o", str(tmp), "-lm"]
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            tmp.unlink(missing_ok=True)
            say(f"{name} build failed ({' '.join(cmd)}):\n{proc.stderr.strip()}")
            if not made:  # without the baseline nothing can load
                return []
            continue
        os.replace(tmp, out)
        made.append(out)
    say(f"built {', '.join(p.name for p in made)} with {cc}")
    return made


try:
    from hatchling.builders.hooks.plugin.interface import BuildHookInterface
except ImportError:  # run as a script, outside a build
    BuildHookInterface = object  # type: ignore[assignment,misc]


class NativeKernelsHook(BuildHookInterface):  # type: ignore[misc,valid-type]
    """Compiles the kernels into the source tree and ships them in the wheel."""

    PLUGIN_NAME = "custom"

    def initialize(self, version: str, build_data: dict) -> None:  # type: ignore[type-arg]
        """Builds the kernels before the wheel is assembled (a no-op for the sdist)."""
        if self.target_name != "wheel":
            return
        made = build_native()
        if not made:
            return
        build_data["pure_python"] = False
        # no Python or torch ABI inside: any Python 3, this platform only
        plat = sysconfig.get_platform().replace("-", "_").replace(".", "_")
        build_data["tag"] = f"py3-none-{plat}"
        if version != "editable":  # an editable install loads them from the source tree
            for path in made:
                build_data["force_include"][str(path)] = f"hlgauss_torch/native/{path.name}"


if __name__ == "__main__":
    sys.exit(0 if build_native() else 1)
