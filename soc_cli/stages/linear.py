"""The linear stages' values (:mod:`soc_cli.numerics.linear`) built once from the artifacts.

Each builder checks the artifact's datasets against the config and the model (an
:class:`~soc_cli.errors.ArtifactError` naming the file, the dataset, the expected and found
shapes, and the command that remakes it) and then against each other (the value's own checks,
reported the same way), so the numerics receive values that fit.
"""

from __future__ import annotations

import numpy as np

from ..artifacts import Artifact
from ..errors import ArtifactError
from ..facts import BY_KIND
from ..numerics.linear import ROM, Gains, Nominal, NoiseModel
from .common import expect_shapes
from .problem import Problem

__all__ = ["nominal_from", "rom_from", "gains_from", "noise_of"]


def _built(artifact: Artifact, make, *args, **kwargs):
    """``make(...)``, its ValueError turned into an ArtifactError naming the file."""
    try:
        return make(*args, **kwargs)
    except ValueError as err:
        raise ArtifactError(f"{artifact.path}: {err}; rerun `{BY_KIND[artifact.kind].command}`") from None


def _array(artifact: Artifact, name: str) -> np.ndarray:
    return np.asarray(artifact[name], float)


def nominal_from(artifact: Artifact, problem: Problem, states: bool) -> Nominal:
    """nominal.h5 as a :class:`Nominal`; its states ``x (N+1, n_x)`` only with ``states``."""
    m, N = problem.model, problem.N
    shapes = {"u": (N, m.n_u), "y": (N + 1, m.n_y)}
    if states:
        shapes["x"] = (N + 1, m.n_x)
    expect_shapes(artifact, shapes, "the config and the model")
    return _built(artifact, Nominal, u=_array(artifact, "u"), y=_array(artifact, "y"),
                  x=_array(artifact, "x") if states else None)


def rom_from(artifact: Artifact, problem: Problem) -> ROM:
    """rom.h5 as a :class:`ROM`, with its performance outputs and POD basis where it has them."""
    m, N = problem.model, problem.N
    r = np.shape(artifact["A"])[1] if np.ndim(artifact["A"]) == 3 else -1
    expect_shapes(artifact, {"A": (N, r, r), "B": (N, r, m.n_u), "C": (N + 1, m.n_y, r)}, "the config and the model")
    optional = {k: _array(artifact, k) for k in ("C_z", "pod_basis", "B_w", "initial_factor", "D_z")
                if k in artifact.arrays}
    if m.n_w is not None:
        if "B_w" not in optional:
            raise ArtifactError(f"{artifact.path}: has no dataset 'B_w', which the model's disturbance channels "
                                f"(n_w = {m.n_w}) need; rerun `{BY_KIND[artifact.kind].command}`")
        expect_shapes(artifact, {"B_w": (N, r, m.n_w)}, "the model's disturbance channels n_w")
    if "C_z" in optional:
        n_z = optional["C_z"].shape[1] if optional["C_z"].ndim == 3 else -1
        expect_shapes(artifact, {"C_z": (N + 1, n_z, r)}, "rom.h5's C")
    if "D_z" in optional and "C_z" in optional:
        expect_shapes(artifact, {"D_z": (N, optional["C_z"].shape[1], m.n_u)}, "rom.h5's C_z and the model")
    if "pod_basis" in optional and "C_z" in optional:
        expect_shapes(artifact, {"pod_basis": (m.n_x, optional["C_z"].shape[1])}, "the model and rom.h5's C_z")
    return _built(artifact, ROM, A=_array(artifact, "A"), B=_array(artifact, "B"), C=_array(artifact, "C"),
                  order=np.asarray(artifact["order"]), **optional)


def gains_from(artifact: Artifact, rom: ROM) -> Gains:
    """gains.h5 as :class:`Gains` designed on ``rom`` (``Q`` where the file has it)."""
    N, r = rom.N, rom.r
    expect_shapes(artifact, {"L": (N, rom.n_u, r), "K": (N + 1, r, rom.n_y), "S": (N + 1, r, r),
                             "P": (N + 1, r, r)}, "rom.h5 and the model")
    if "Q" in artifact.arrays:
        expect_shapes(artifact, {"Q": (N + 1, r, r)}, "rom.h5")
    if "M" in artifact.arrays:
        expect_shapes(artifact, {"M": (N, r, rom.n_u), "R": (N, rom.n_u, rom.n_u)}, "rom.h5 and the model")
    if "L_u" in artifact.arrays:      # the task's rate weight (numerics/control/rate.py)
        expect_shapes(artifact, {"L_u": (N, rom.n_u, rom.n_u), "S_u": (N + 1, r + rom.n_u, rom.n_u),
                                 "R_d": (rom.n_u, rom.n_u)}, "rom.h5 and the model")
    return _built(artifact, Gains, **{k: _array(artifact, k)
                                      for k in ("L", "K", "S", "P", "Q", "R", "M", "L_u", "S_u", "R_d")
                                      if k in artifact.arrays})


def noise_of(problem: Problem) -> NoiseModel:
    """The problem's noise (its square roots as the problem resolved them)."""
    return NoiseModel(W=problem.W, V=problem.V, initial_var=problem.initial_var,
                      W_sqrt=problem.W_sqrt, V_sqrt=problem.V_sqrt, disturbance=problem.n_w is not None,
                      initial_factor=problem.initial_factor)
