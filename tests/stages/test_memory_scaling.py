"""No stage forms an n_x x n_x matrix: the whole pipeline at n_x = 20,000 stays far below n_x^2."""

import tracemalloc

from soc_cli.config import config_from_dict
from soc_cli.stages import run_pipeline

N_X = 20_000


def test_pipeline_memory_grows_like_m_nx_not_nx_squared(tmp_path):
    cfg = config_from_dict({
        "model": {"name": "heat1d", "params": {"n": N_X}},
        "horizon": {"steps": 6},
        "noise": {"initial_cov": 1.0},
        "cost": {"hold_start": 0.5},
        "optimize": {"max_iter": 2, "ensemble_size": 4, "knot_spacing": 2},
        "identify": {"p": 2, "q": 2},
        "evaluate": {"runs": 50, "controllers": ["closed_loop", "open_loop"], "figures": False},
    })
    tracemalloc.start()
    run_pipeline(cfg, tmp_path)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    one_dense_matrix = N_X * N_X * 8  # 3.2 GB
    assert peak < one_dense_matrix / 10, f"peak {peak / 2**20:.0f} MiB"
    assert (tmp_path / "evaluation.h5").is_file()
