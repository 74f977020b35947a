"""IK accuracy and speed against modern_robotics: ``python bench/ik.py [--n 1000] [--profile field]``.

The benchmark lives in the installed integration layer (:mod:`services.integration.ik_bench`) so
its functions are tested there; this is its command line from a checkout.
"""

import os

# One BLAS thread for every solver, set before numpy loads (see services.integration.ik_bench).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from services.integration.ik_bench import main  # noqa: E402

if __name__ == "__main__":
    raise SystemExit(main())
