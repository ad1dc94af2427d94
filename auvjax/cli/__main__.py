"""``python -m auvjax.cli``: the ``auvjax`` command."""

import sys

from auvjax.cli import main

sys.exit(main())
