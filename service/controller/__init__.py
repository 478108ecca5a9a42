"""The feed-forward quality controller (paper section II-B): the OCP of Eq.
quality_control_formulation with ε = 0, built once per bundle from its mean path, compiled to C
and cached by content hash, solved per product with a wall-time deadline.

    ctl = FeedforwardController(bundle, ControllerConfig())   # or (mean_path, schema=...)
    ctl.warm()
    h1 = ctl.propagate(1, None, {...stage-1 inputs...})
    res = ctl.solve(1, h1, tracked={"l1": ...})               # -> FeedforwardResult
"""

from .config import ControllerConfig
from .controller import BuildInfo, FeedforwardController, FeedforwardResult
from .problem import FeedforwardProblem

__all__ = ["BuildInfo", "ControllerConfig", "FeedforwardController", "FeedforwardProblem",
           "FeedforwardResult"]
