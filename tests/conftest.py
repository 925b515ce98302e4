"""pytest configuration for the asm_rs test suite.

- registers the ``slow`` marker (slow tests are collected and run by default;
  deselect them with ``-m "not slow"``);
- turns warnings into errors, as the house style asks;
- puts this folder on sys.path so that tests can ``import dense``;
- pins OpenBLAS to one thread before NumPy loads: the dense reference works on
  small matrices, and on a busy 2-core machine a multi-threaded BLAS spins and
  runs them hundreds of times slower.
"""

import os
import sys

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def pytest_configure(config):
    config.addinivalue_line(
        "markers", "slow: long engine runs (still run by default; -m 'not slow' skips them)"
    )
    config.addinivalue_line("filterwarnings", "error")
