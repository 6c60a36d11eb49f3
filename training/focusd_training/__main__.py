"""`python -m focusd_training train | evaluate | export` (see `focusd_training.train`)."""

import sys

from .train import main

sys.exit(main())
