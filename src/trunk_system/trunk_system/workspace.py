"""
The workspace folder that the installed tools write into and read the README from.

An installed module cannot find the repository from its own ``__file__`` (it lives in
install/), so the root is ``$TRUNK_WS`` (exported by ``src/bootstrap.sh``) or, without
it, the current directory.
"""

import os


def workspace_root() -> str:
    """Return the workspace root: ``$TRUNK_WS`` if set, else the current directory."""
    return os.path.abspath(os.environ.get('TRUNK_WS') or os.getcwd())
