import sys

from ._stop import STOP

STOP.install()  # before the heavy imports: a Ctrl-C during start-up is a clean stop, never a traceback

from .cli import main  # noqa: E402

sys.exit(main())
