"""Hand-eye calibration accuracy in the twin, every OpenCV solver side by side:
``python bench/calibration.py [--trials 8] [--views 15] [--profile field]``.

The benchmark lives in the installed integration layer (:mod:`services.integration.calibration_bench`)
so its functions are tested there; this is its command line from a checkout.
"""

from services.integration.calibration_bench import main

if __name__ == "__main__":
    raise SystemExit(main())
