"""Controllers at the servo rate, one interface (see :mod:`niasa_jax.models.control.pid`)."""

from .niasa import NIASA as NIASA
from .niasa import NIASAParams as NIASAParams
from .niasa import NIASAState as NIASAState
from .pid import PID as PID
from .pid import PIDParams as PIDParams
from .pid import PIDState as PIDState
