"""soc_cli: data-based stochastic control of large, partially observed systems.

The separation-based method of Yu, Rafieisakhaei and Chakravorty: open-loop trajectory
optimization in belief space (EnKF over a black box), time-varying ERA identification of a
reduced-order LTV model around the nominal, and LQG feedback designed on that model.

Python API::

    from soc_cli import load_config, build_model, run_optimize, load_artifact
    cfg = load_config("configs/heat1d_paper.yaml")
    cfg = cfg.with_overrides({"optimize.seed": 3})     # validated; recorded in the artifacts
    model = build_model(cfg.model)
    result = run_optimize(cfg, "runs/heat1d_paper")   # a StageResult: path, summary, seconds
    nominal = load_artifact(result.path)              # nominal["u"], nominal["cost"], nominal.attrs
"""

from ._version import __version__
from .artifacts import load_artifact
from .config import Config, load_config
from .models import build_model
from .progress import Progress
from .stages import StageResult, run_design, run_evaluate, run_identify, run_optimize, run_pipeline

__all__ = ["__version__", "Config", "load_config", "build_model", "load_artifact", "Progress", "StageResult",
           "run_optimize", "run_identify", "run_design", "run_evaluate", "run_pipeline"]
