"""fitting: inverse fitting of coatjax's binder and structure parameters to measured coating data.

``calibrate`` fits A, B (eq. 1) and the bond criterion rn to ``Target`` measurements with the
smooth surrogate model's exact Jacobian; ``profile_rn`` fits rn by a
one-dimensional search with A, B fitted at each rn; ``rn_interval`` gives rn's interval from the
profile of the loss; ``fit_film`` fits eq. (1) to a pure binder film.
"""
from fitting.calibrate import Fit, calibrate
from fitting.film import film_figures, fit_film
from fitting.interval import Interval, rn_interval
from fitting.loss import Schedule
from fitting.profile import Profile, profile_rn
from fitting.parameters import NAMES, Space, rn_range
from fitting.targets import QUANTITIES, TESTS, Target, read_targets, write_targets

__all__ = ["Fit", "calibrate", "film_figures", "fit_film", "Interval", "rn_interval", "NAMES", "Profile", "profile_rn", "Schedule", "Space", "rn_range", "QUANTITIES", "TESTS",
           "Target", "read_targets", "write_targets"]
