"""``python -m niasa_jax.cli ...`` = ``niasa ...``."""

import sys

from . import entry

sys.exit(entry())
