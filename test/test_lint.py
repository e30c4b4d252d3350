"""
ament_flake8 and ament_pep257 over src/'s scripts and test/, with the packages' rules.

The packages under src/ (trunk_tools, trunk_system) lint themselves, as every
package does (their test/test_flake8.py and test/test_pep257.py).
"""

import glob
import multiprocessing
import os

from ament_flake8.main import main_with_errors
from ament_pep257.main import main as pep257_main
from conftest import ROOT
import pytest

PATHS = sorted(glob.glob(os.path.join(ROOT, 'src', '*.py'))) + [os.path.join(ROOT, 'test')]


@pytest.mark.flake8
@pytest.mark.linter
def test_flake8():
    # a process pool started afresh: forked from a process with numba loaded, a worker
    # can crash
    method = multiprocessing.get_start_method(allow_none=True)
    multiprocessing.set_start_method('spawn', force=True)
    try:
        rc, errors = main_with_errors(argv=PATHS)
    finally:
        multiprocessing.set_start_method(method, force=True)
    assert rc == 0, 'Found %d code style errors / warnings:\n' % len(errors) + \
        '\n'.join(errors)


@pytest.mark.linter
@pytest.mark.pep257
def test_pep257():
    rc = pep257_main(argv=PATHS)
    assert rc == 0, 'Found code style errors / warnings'
