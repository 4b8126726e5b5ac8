"""The adaptive controllers: none, RWM's pi_c (paper section 3.3, algorithm 1), Theorem 1's
Jacobian law, gain identification and the oracle. Pure math: tensors in, tensors out.

The adaptive controllers see only the latent, the base action and the latent error of the
frozen world model `F`; none of them knows the true perturbation (the oracle, a ceiling, is
told it).

`BoundedController` wraps every controller the session uses, so each of them is bounded by
construction: its output is projected onto the corrections the executed action
`clip(a0 + a_c, -b, b)` can use (never beyond `2 b` in any component), a component whose
projection is active stops integrating outwards (anti-windup, in the controller's own update),
and a divergence guard restores the last good controller state and counts the event.

One module each: `base` (Transition, the protocol, the usable range), `none`, `rwm`,
`jacobian`, `identify`, `oracle`, `bounded`.
"""

from rwm_lab.core.controllers.base import (
    Controller,
    Dynamics,
    Stateless,
    Transition,
    anti_windup,
    gauss_newton,
    usable_range,
)
from rwm_lab.core.controllers.bounded import BoundedController
from rwm_lab.core.controllers.identify import IdentifyController
from rwm_lab.core.controllers.jacobian import GAIN_FLOOR, GAIN_LIMIT, MODES, JacobianController
from rwm_lab.core.controllers.none import NoController
from rwm_lab.core.controllers.oracle import OracleController, undo_perturbation
from rwm_lab.core.controllers.rwm import RWMConfig, RWMController, controller_mlp

__all__ = [
    "GAIN_FLOOR",
    "GAIN_LIMIT",
    "MODES",
    "BoundedController",
    "Controller",
    "Dynamics",
    "IdentifyController",
    "JacobianController",
    "NoController",
    "OracleController",
    "RWMConfig",
    "RWMController",
    "Stateless",
    "Transition",
    "anti_windup",
    "controller_mlp",
    "gauss_newton",
    "undo_perturbation",
    "usable_range",
]
