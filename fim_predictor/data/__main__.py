"""Entry point of ``python -m fim_predictor.data``."""

import sys

from fim_predictor.data.cli import main

sys.exit(main())
