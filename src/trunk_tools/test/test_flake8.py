"""ament_flake8 over the package (99 columns, single quotes, import order)."""
import multiprocessing

from ament_flake8.main import main_with_errors
import pytest


@pytest.mark.flake8
@pytest.mark.linter
def test_flake8():
    # flake8 checks the files in a process pool: forked from a pytest process whose other
    # tests have loaded numba (LLVM's threads), a worker can crash; start them afresh
    method = multiprocessing.get_start_method(allow_none=True)
    multiprocessing.set_start_method('spawn', force=True)
    try:
        rc, errors = main_with_errors(argv=[])
    finally:
        multiprocessing.set_start_method(method, force=True)
    assert rc == 0, 'Found %d code style errors / warnings:\n' % len(errors) + \
        '\n'.join(errors)
