"""``python -m koopline``: the ``koopline`` command."""

import sys

from koopline.cli import main

sys.exit(main())
