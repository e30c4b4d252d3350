"""
Run the workspace's tests, package by package, then the workspace tests.

Each package's test/ folder runs in its own pytest process (as `colcon test` does,
from the package's folder, so the linters see that package), then the workspace-level
test/. Prints one closing line 'N passed, N failed, N skipped' and
exits non-zero when anything failed or when no test ran at all.

Run through src/run_tests, which sets the environment up first.
"""

import argparse
import os
import subprocess
import sys
import time
import xml.etree.ElementTree as ET

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# package name -> its folder, relative to the root
PACKAGES = {'trunk_kinematics': 'trunk_kinematics', 'trunk_sim': 'trunk_sim',
            'trunk_vision': 'trunk_vision', 'trunk_controller': 'trunk_controller',
            'trunk_tools': os.path.join('src', 'trunk_tools'),
            'trunk_system': os.path.join('src', 'trunk_system')}


def _suites():
    out = [p for p, d in PACKAGES.items() if os.path.isdir(os.path.join(ROOT, d, 'test'))]
    if os.path.isdir(os.path.join(ROOT, 'test')):
        out.append('test')
    return out


def _counts(junit_path):
    if not os.path.isfile(junit_path):
        return None
    root = ET.parse(junit_path).getroot()
    suites = [root] if root.tag == 'testsuite' else list(root.iter('testsuite'))
    total = {'tests': 0, 'failures': 0, 'errors': 0, 'skipped': 0}
    for s in suites:
        for k in total:
            total[k] += int(s.get(k, 0))
    return total


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0].strip())
    parser.add_argument('suites', nargs='*', help='packages to test (default: all), '
                        'or "test" for the workspace tests')
    parser.add_argument('pytest_args', nargs=argparse.REMAINDER,
                        help='after --: extra arguments for pytest')
    argv = sys.argv[1:]
    extra = []
    if '--' in argv:
        i = argv.index('--')
        argv, extra = argv[:i], argv[i + 1:]
    args = parser.parse_args(argv)
    suites = args.suites or _suites()
    results_dir = os.path.join(ROOT, 'log', 'test_results')
    os.makedirs(results_dir, exist_ok=True)
    passed = failed = skipped = 0
    broken = []
    for suite in suites:
        cwd = os.path.join(ROOT, PACKAGES.get(suite, suite))
        if not os.path.isdir(os.path.join(cwd, 'test')) and suite != 'test':
            print(f'[run_tests] no such test suite: {suite}', flush=True)
            broken.append(suite)
            continue
        junit = os.path.join(results_dir, f'{suite}.xml')
        if os.path.exists(junit):
            os.remove(junit)
        target = '.' if suite == 'test' else 'test'
        cmd = [sys.executable, '-m', 'pytest', target, '-p', 'no:cacheprovider',
               '--junitxml', junit, '-o', 'junit_family=xunit2', '-q', '-rfEs'] + extra
        print(f'[run_tests] {suite}: {" ".join(cmd[2:])}', flush=True)
        start = time.monotonic()
        rc = subprocess.call(cmd, cwd=cwd)
        c = _counts(junit)
        took = time.monotonic() - start
        if c is None:
            print(f'[run_tests] {suite}: pytest exited {rc} without results', flush=True)
            broken.append(suite)
            continue
        f = c['failures'] + c['errors']
        s = c['skipped']
        p = c['tests'] - f - s
        passed, failed, skipped = passed + p, failed + f, skipped + s
        print(f'[run_tests] {suite}: {p} passed, {f} failed, {s} skipped '
              f'in {took:.1f} s', flush=True)
        if rc not in (0, 5) or f:
            broken.append(suite)
    print(f'{passed} passed, {failed} failed, {skipped} skipped', flush=True)
    if broken:
        print(f'[run_tests] FAILED: {", ".join(broken)}', flush=True)
        return 1
    if passed == 0:
        print('[run_tests] FAILED: no test ran', flush=True)
        return 1
    return 0


if __name__ == '__main__':
    sys.exit(main())
