"""The discretization kernels compiled ahead of time, so that a process does not pay numba.

kernels.py is the one source of the kernels. Run through numba's JIT, a process pays ~0.3 s
to import numba and ~0.25 s to load the cached machine code at its first solve: most of the
start-up of `trajdiffuser solve` (0.1 s of solving). `make install` compiles the entry
kernels once, ahead of time, into an extension module beside this file (numba.pycc: the
same numba compiler, no numba at run time); `load_kernels` takes it when it was built from
the current kernels.py (a SHA-256 beside it says so), else the JIT kernels. The results are
identical (tests/test_kernels.py). A build that fails (no compiler, a numba without pycc)
says so in one line, and everything runs on the JIT as before.

    python -m trajdiffuser.optimizer.aot     # build (make install runs it)
"""

from __future__ import annotations

import hashlib
import importlib
import sys
from pathlib import Path

MODULE = "_kernels_aot"
HERE = Path(__file__).resolve().parent
SOURCE = HERE / "kernels.py"
STAMP = HERE / f"{MODULE}.sha256"  # the SHA-256 of the kernels.py the module was built from
# the entry kernels' signatures: C-contiguous float64 arrays (discretize.py makes them so)
_ARGS = "(f8[:,::1], f8[:,::1], f8, i8, f8[::1], f8, f8[::1], f8[:,::1], f8[:,::1])"
SIGNATURES = {"foh_discretize": "Tuple((f8[:,:,::1], f8[:,::1], f8[:,::1]))" + _ARGS,
              "foh_propagate": "f8[:,::1]" + _ARGS, "foh_rollout": "f8[:,::1]" + _ARGS}


def source_hash() -> str:
    return hashlib.sha256(SOURCE.read_bytes()).hexdigest()


def load_kernels():
    """The module whose foh_discretize / foh_propagate the discretization calls: the
    ahead-of-time build when it is there and current, else kernels.py under numba's JIT."""
    try:
        if STAMP.read_text().strip() == source_hash():
            return importlib.import_module(f"{__package__}.{MODULE}")
    except (OSError, ImportError):
        pass
    from . import kernels

    return kernels


def build(output_dir: Path = HERE) -> Path:
    """Compile the entry kernels into output_dir/_kernels_aot*.so and write the stamp."""
    import warnings

    with warnings.catch_warnings():  # numba marks pycc as pending deprecation
        warnings.simplefilter("ignore")
        from numba.pycc import CC

        from . import kernels

        cc = CC(MODULE)
        cc.output_dir = str(output_dir)
        cc.target_cpu = "host"  # built where it runs: the host's instruction set, as the JIT uses
        cc.verbose = False
        for name, signature in SIGNATURES.items():
            cc.export(name, signature)(getattr(kernels, name).py_func)
        cc.compile()
    (output_dir / STAMP.name).write_text(source_hash() + "\n")
    return output_dir


def main() -> int:
    try:
        build()
    except Exception as exc:  # any failure: the JIT kernels remain, and the user is told
        print(f"trajdiffuser: ahead-of-time kernels not built ({type(exc).__name__}: {str(exc)[:120]}); "
              "the numba JIT kernels are used (slower start-up, same results)", file=sys.stderr)
        return 0
    print(f"trajdiffuser: ahead-of-time kernels built in {HERE}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
