"""``python -m endonav.vessel_builder`` is the ``vessel-builder`` command."""

import sys

from .cli import main

sys.exit(main())
