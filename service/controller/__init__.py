"""The feed-forward quality controller (paper section II-B): the OCP of Eq.
quality_control_formulation with ε = 0, built once per bundle from its mean path, compiled to C
and cached by content hash, solved per product with a wall-time deadline.

    ctl = FeedforwardController(bundle, ControllerConfig())   # or (mean_path, schema=...)
    ctl.warm()
    h1 = ctl.propagate(1, None, {...stage-1 inputs...})
    res = ctl.solve(1, h1, tracked={"l1": ...})               # -> FeedforwardResult

The build is four public steps (:mod:`.pipeline`), each re-usable on its own:
``describe`` → ``generate`` (C + manifest) → ``compile_library`` (.so) → ``load``.
"""

from .config import ControllerConfig
from .controller import BuildInfo, FeedforwardController, FeedforwardResult, QualityCorrection
from .pipeline import (
    CompiledLibrary,
    ControllerDescription,
    GeneratedSource,
    compile_library,
    describe,
    generate,
    load,
)
from .problem import FeedforwardProblem

__all__ = ["BuildInfo", "CompiledLibrary", "ControllerConfig", "ControllerDescription",
           "FeedforwardController", "FeedforwardProblem", "FeedforwardResult", "GeneratedSource",
           "QualityCorrection",
           "compile_library", "describe", "generate", "load"]
