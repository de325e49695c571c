"""``python -m niasa_jax.cli ...`` = ``niasa ...``."""

import sys

from . import main

sys.exit(main())
