"""Names to objects: every predictor and planner the commands and the library build by name.

The numpy predictors come from `tpp.prediction.PREDICTORS`; the learned ones (`learned`,
`raster`, `predictionnet`, `learned-gaussian`) and checkpoint paths need the `torch` extra and are
imported only when asked for.
"""

from __future__ import annotations

from pathlib import Path

from tpp.config import PlannerConfig, PredictorConfig
from tpp.planner.tpp import TreePlanner
from tpp.prediction import PREDICTORS, Predictor

LEARNED_NAMES = ("learned", "raster", "predictionnet", "learned-gaussian")
PREDICTOR_NAMES = (*PREDICTORS, *LEARNED_NAMES)
PREDICTOR_HELP = f"predictor: {', '.join(PREDICTOR_NAMES)}, or a checkpoint path"


def _learned():
    """`tpp.learning.learned`, which needs torch (the `torch` extra)."""
    try:
        from tpp.learning import learned
    except ModuleNotFoundError as error:
        if error.name != "torch":
            raise
        raise ValueError(
            'the learned predictors need PyTorch: pip install "torch==2.13.0" -e ".[torch]"'
        ) from None
    return learned


def check_predictor_names(names: tuple[str, ...]) -> None:
    """Refuse, without building anything, a predictor name that is neither known nor a checkpoint
    file (`make_predictor` would refuse it later, after work done for nothing)."""
    unknown = [name for name in names if name not in PREDICTOR_NAMES and not Path(name).is_file()]
    if unknown:
        raise ValueError(f"unknown predictor(s) {', '.join(unknown)}; {PREDICTOR_HELP}")


def make_predictor(name: str, config: PredictorConfig | None = None, **options) -> Predictor:
    """The predictor called `name` (built with `config` and `options`, e.g. `num_modes=4` for
    "reactive"), or a learned model loaded from a checkpoint path.

    Raises ValueError for an unknown name, listing the known ones.
    """
    config = PredictorConfig() if config is None else config
    if name in PREDICTORS:
        return PREDICTORS[name](config=config, **options)
    if name in LEARNED_NAMES:
        return _learned().LEARNED_PREDICTORS[name](config=config, **options)
    if Path(name).is_file():
        return _learned().from_checkpoint(name, config=config, **options)
    raise ValueError(
        f"unknown predictor {name!r}; known: {', '.join(PREDICTOR_NAMES)} or a checkpoint path"
    )


def make_planner(
    name: str, predictor: str | Predictor = "kinematic", config: PlannerConfig | None = None
) -> TreePlanner:
    """A planner by name ("tpp", "nce", "ncr", "ncg") with a predictor by name or instance."""
    config = config or PlannerConfig()
    if isinstance(predictor, str):
        predictor = make_predictor(predictor, config.predictor)
    return TreePlanner(name=name, predictor=predictor, config=config)
