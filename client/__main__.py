"""``python -m client ARGS`` runs the ``ippc`` command line (as the console script does); daemons and tests
started as subprocesses use it, so they need no installed script."""

import sys

from client.commands.cli import main

sys.exit(main())
