"""The study's configuration: the typed :class:`~niasa_jax.config.study.Study`, the schema of its
dict form (defaults, distributions, validation: :mod:`.schema`), TOML writing (:mod:`.toml_io`) and
identified plant files as study settings (:mod:`.plant`).

The schema's names are re-exported here (``from niasa_jax.config import DEFAULTS, load_config``).
"""

from .schema import DEFAULTS as DEFAULTS
from .schema import DISTRIBUTIONS as DISTRIBUTIONS
from .schema import FRICTION_MODELS as FRICTION_MODELS
from .schema import MAX_OMEGA_H as MAX_OMEGA_H
from .schema import PRECISIONS as PRECISIONS
from .schema import PROFILES as PROFILES
from .schema import RANDOM_KEYS as RANDOM_KEYS
from .schema import auto_ki as auto_ki
from .schema import check_substeps as check_substeps
from .schema import deep_merge as deep_merge
from .schema import dist_bounds as dist_bounds
from .schema import load_config as load_config
from .schema import max_friction_stiffness as max_friction_stiffness
from .schema import nominal_mass as nominal_mass
from .schema import read_toml as read_toml
from .schema import resolved_ki as resolved_ki
from .schema import validate as validate
