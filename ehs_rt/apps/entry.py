"""The ``ehs-rt`` console script: :func:`ehs_rt.apps.cli.main`, except for ``ehs-rt ctl``.

``ehs-rt ctl`` is answered without importing the other commands. On the controller it runs
beside the 200 Hz loop, and the whole command line's import (numpy, numba, python-can and
what they pull in: 1-2 s of CPU on these 2-core machines, measured in docs/operator.md,
"Commanding a running rig") would compete with the loop for the cores before a one-line
request. Hence the imports inside
:func:`main`: which one is loaded is the point of this module.
"""

from __future__ import annotations

import sys


def main(argv: list[str] | None = None) -> int:
    """``ehs-rt ARGS``: the exit status of the command."""
    args = sys.argv[1:] if argv is None else argv
    if args[:1] == ["ctl"]:
        from ehs_rt.apps import ctl
        return ctl.main(args[1:])
    from ehs_rt.apps import cli
    return cli.main(argv)


if __name__ == "__main__":
    sys.exit(main())
