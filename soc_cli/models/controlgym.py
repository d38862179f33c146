"""controlgym's environments as noise-free, batched black boxes (``model: {name: controlgym}``).

``model: {name: controlgym, params: {env: ID, ...}}``; the other params go to the environment's
constructor (controlgym's own names: ``n_state``, ``n_action``, ``n_observation``,
``sample_time``, ``diffusivity_constant``, ...). Optional extra: ``pip install
'soc_cli[controlgym]'``.

What the adapter changes
------------------------
- **No noise of its own.** soc adds process and measurement noise (``noise`` section), so the
  environment's are switched off: ``process_noise_cov = sensor_noise_cov = 0`` (PDEs),
  ``noise_cov = random_init_state_cov = 0`` (linear), and a PDE's random initial amplitude,
  spread or offset has width 0 (its mean; give ``init_amplitude_width`` etc. to draw one, with
  ``seed``). Giving one of the noise parameters is refused.
- **Batched steps, the environment's own numbers.** Linear environments (the 37 ``.mat``
  systems, ``convection_diffusion_reaction``, ``wave``, ``schrodinger``) step with their exact
  discrete matrices: ``X A' + U B2'``. The nonlinear PDEs step by the environment's ETDRK4
  scheme (its linear operator, its contour-integral coefficients, its number of substeps
  ``int(sample_time // integration_time)``, its 3/2 anti-aliasing), with the coefficients
  computed once and all rollouts transformed together along the last axis. The nonlinear
  term of each PDE is written out batched in :data:`_NONLINEAR` and checked against the
  environment's own function at construction; an environment not in the table, or one whose
  check fails (another controlgym version), calls the environment's function row by row
  (correct, slower).
- ``observe(X) = X C'`` (the environment's sensor matrix; its D21 noise term is zero: soc adds
  the measurement noise).

The benchmark's own problem (linear systems)
--------------------------------------------
The environment's noise is off inside the environment, but its statistics are offered, so that
soc can state controlgym's problem itself (the noise language of the framework):

- ``performance(x, u) = x C1' + u D12'`` (``n_z`` outputs): the environment's reward is
  ``-||z||^2 = -(x'Qx + u'Ru + 2x'Su)`` with its ``Q = C1'C1``, ``R = D12'D12`` (ac1, ac6, ac8:
  ``lambda_max(D12'D12) I``), ``S = C1'D12``, exposed as attributes ``Q``, ``R``, ``S`` (and the
  environment's ``B1``, ``C1``, ``D11``, ``D12``, ``D21``). :meth:`ControlgymModel.default_cost`
  (what ``cost: {}`` states) is that task in the cost language (``performance_weight`` 1,
  ``control_weight`` the part of R that ``D12'D12`` lacks, no state weight).
- Disturbances: ``n_w`` channels, ``step(x, u, k, w)`` adds ``w B1'`` (w None: none, at no cost).
  controlgym draws ``w_k ~ N(0, noise_cov I)`` and measures ``y_k = C x_k + D21 w_k`` with the
  same w_k; the sensor noise is therefore correlated with the disturbance, ``E[w_k v_k'] =
  noise_cov D21'`` (attribute ``noise_cross_cov``, (n_w, n_y); zero where D21 and B1 use separate
  channels of w). :meth:`ControlgymModel.default_noise` gives ``process_cov = noise_cov`` (on the
  n_w channels), ``measurement_cov = noise_cov D21 D21' + floor I`` and ``initial_cov: model``.
- The floor (attribute ``measurement_floor``): where ``D21 D21'`` is singular (noise-free
  sensors: he1, toy, umv, dis1, psm, bdt1, ...; the Kalman filter's innovation covariance can
  become singular), an independent sensor noise of variance ``1e-10`` times the largest
  eigenvalue of ``C (noise_cov B1 B1' + random_init_state_cov I) C' + noise_cov D21 D21'`` (the
  outputs' fresh noise after one step plus their initial spread): below it the exact LQG's cost
  changes by less than 0.05 % on the benchmark table's systems (psm, the most sensitive, moves
  from 25.128 at 1e-10 to 25.126 at 1e-12; 26.1 at 1e-6), and the innovation covariance keeps a
  condition number <= 1e10 (:func:`soc_cli.numerics.control.exact_lqg.measurement_floor`).
- ``initial_spread() = sqrt(random_init_state_cov) I`` (n_x, n_x): controlgym draws
  ``x_0 ~ N(init_state, random_init_state_cov I)``; ``initial_state()`` is ``init_state``.
- ``n_steps``: the environment's episode length (1000 by default), the benchmark's horizon.

``noise_cov`` and ``random_init_state_cov`` are the constructor's defaults (0.1 and 0.1):
passing them is still refused (soc's ``noise`` section sets the noise a run uses).
PDEs: attributes ``Q``, ``R`` (the environment's ``Q_weight I``, ``R_weight I``), ``S = 0``,
``target`` (its ``target_state``) and ``n_steps``.

Metadata: ``dt = sample_time``; ``coords`` the environment's grid (``wave`` and
``schrodinger`` hold two fields on it: ``grid_shape (2, n_state/2)``, coords (field, x));
bounds ``±action_limit`` when it is finite; ``default_cost()`` the environment's own stage
cost: on the PDEs ``(x - target)' Q (x - target) + u' R u`` in soc's terms (target = its
``target_state``, ``state_weight = Q n_x``, ``control_weight = R``), on the linear systems the
H2 cost above.

torch
-----
controlgym 1.0's ``__init__`` imports ``controlgym.controllers``, whose PPO imports torch.
Before the first import, :func:`import_envs` puts a stand-in for ``controlgym.controllers``
into ``sys.modules``: ``import controlgym`` then works without torch, and the real subpackage
(and torch) is imported the first time one of its names is used (``controlgym.controllers.LQR``),
so code that wants controlgym's controllers in the same process still gets them. Nothing is
done when controlgym was imported already. :func:`import_controller_module` loads one module of
the subpackage (``lqg``: controlgym's LQG, numpy and scipy only) through the stand-in, so
without torch (bench/controlgym_table.py runs controlgym's own LQG that way).
"""

from __future__ import annotations

import difflib
import importlib
import importlib.machinery
import importlib.resources
import importlib.util
import inspect
import re
import sys
import types
import warnings
from typing import Any, Callable

import numpy as np

from ..errors import ModelError
from ..numerics.control.exact_lqg import measurement_floor

__all__ = ["make_controlgym", "ControlgymModel", "import_envs", "import_controller_module", "environment_ids"]

_INSTALL = ("pip install 'soc_cli[controlgym]' (controlgym declares torch, which soc does not need: "
            "`pip install controlgym --no-deps gymnasium==0.29.1` installs it without)")
_NOISE_PARAMS = ("process_noise_cov", "sensor_noise_cov", "noise_cov", "random_init_state_cov")
_ARRAY_PARAMS = ("target_state", "init_state")


class _LazyControllers(types.ModuleType):
    """Stands in for ``controlgym.controllers`` until one of its names is used (module docstring)."""

    def __getattr__(self, name: str) -> Any:
        if name.startswith("__"):
            raise AttributeError(name)
        if sys.modules.get(self.__name__) is self:
            del sys.modules[self.__name__]
        real = importlib.import_module(self.__name__)  # the real subpackage: needs torch
        parent = sys.modules.get("controlgym")
        if parent is not None:
            parent.controllers = real
        return getattr(real, name)


def import_envs() -> types.ModuleType:
    """``controlgym.envs``, imported without torch; ModelError when controlgym is missing."""
    if "controlgym.envs" in sys.modules:
        return sys.modules["controlgym.envs"]
    try:
        spec = importlib.util.find_spec("controlgym")
    except (ImportError, ValueError):
        spec = None
    if spec is None or not spec.submodule_search_locations:
        raise ModelError(f"model.name: controlgym is not installed; {_INSTALL}")
    if "controlgym" not in sys.modules and "controlgym.controllers" not in sys.modules:
        _install_stub(spec)
    try:
        return importlib.import_module("controlgym.envs")
    except ImportError as err:
        raise ModelError(f"model.name: controlgym cannot be imported ({type(err).__name__}: {err}); {_INSTALL}") from None


def _install_stub(spec: importlib.machinery.ModuleSpec) -> None:
    location = [f"{next(iter(spec.submodule_search_locations))}/controllers"]
    stub = _LazyControllers("controlgym.controllers")
    stub.__spec__ = importlib.machinery.ModuleSpec("controlgym.controllers", None, is_package=True)
    stub.__spec__.submodule_search_locations = location
    stub.__path__ = location
    sys.modules["controlgym.controllers"] = stub


def import_controller_module(name: str) -> types.ModuleType:
    """``controlgym.controllers.<name>`` (e.g. ``lqg``) without the subpackage's ``__init__`` (so without torch)."""
    import_envs()
    if "controlgym.controllers" not in sys.modules:
        spec = importlib.util.find_spec("controlgym")
        _install_stub(spec)
    return importlib.import_module(f"controlgym.controllers.{name}")


def environment_ids() -> tuple[list[str], dict[str, type]]:
    """The linear systems' ids and the PDE environments' classes by id."""
    envs = import_envs()
    source = importlib.resources.files("controlgym.envs.linear_control_src")
    linear = sorted(p.name[:-4] for p in source.iterdir() if p.name.endswith(".mat"))
    pdes = {}
    for name, cls in vars(envs).items():
        if isinstance(cls, type) and issubclass(cls, envs.PDE) and cls is not envs.PDE and name.endswith("Env"):
            pdes[re.sub(r"(?<!^)(?=[A-Z])", "_", name[:-3]).lower()] = cls
    return linear, pdes


def make_controlgym(env: str | None = None, **params: Any) -> "ControlgymModel":
    """The controlgym environment ``env`` built with ``params``, noise off (module docstring)."""
    if env is None:
        raise ModelError("model.params.env: required: the id of a controlgym environment, "
                         "e.g. convection_diffusion_reaction, burgers or ac1")
    linear, pdes = environment_ids()
    if env not in linear and env not in pdes:
        close = difflib.get_close_matches(str(env), linear + sorted(pdes), n=1)
        hint = f" (did you mean '{close[0]}'?)" if close else ""
        raise ModelError(f"model.params.env: unknown controlgym environment {env!r}{hint}; PDEs: "
                         f"{', '.join(sorted(pdes))}; linear systems: {', '.join(linear)}")
    for key in _NOISE_PARAMS:
        if key in params:
            raise ModelError(f"model.params.{key}: controlgym's own noise is switched off under soc, which adds "
                             "its own (noise.process_cov, noise.measurement_cov)")
    envs = import_envs()
    cls = envs.LinearControlEnv if env in linear else pdes[env]
    accepted = [p for p in inspect.signature(cls).parameters if p != "id"]
    unknown = sorted(set(params) - set(accepted))
    if unknown:
        raise ModelError(f"model.params: controlgym environment {env!r} does not accept "
                         f"{', '.join(unknown)} (it accepts: env, {', '.join(p for p in accepted if p not in _NOISE_PARAMS)})")
    kwargs = {k: (np.asarray(v, dtype=float) if k in _ARRAY_PARAMS and v is not None else v) for k, v in params.items()}
    statistics = {name: float(inspect.signature(cls).parameters[name].default)
                  for name in ("noise_cov", "random_init_state_cov") if name in accepted}
    if env in linear:
        kwargs.update(id=env, noise_cov=0.0, random_init_state_cov=0.0)
    else:
        kwargs.update(process_noise_cov=0.0, sensor_noise_cov=0.0)
        for name in accepted:  # a random initial shape: its mean unless a width is given
            if name.startswith("init_") and name.endswith("_width") and name not in params:
                kwargs[name] = 0.0
    try:
        with warnings.catch_warnings():  # controlgym 1.0 loads its .mat files by a deprecated API
            warnings.simplefilter("ignore", DeprecationWarning)
            instance = cls(**kwargs)
    except Exception as err:  # controlgym checks its arguments with asserts
        raise ModelError(f"model.params: controlgym environment {env!r} refused them "
                         f"({type(err).__name__}: {err or 'an assertion failed'})") from None
    return ControlgymModel(instance, env, **statistics)


# --- the batched nonlinear terms of the PDEs (ETDRK4's N(v) without the control) --------------
# Each entry: env -> (coefficient over the wavenumbers, pointwise nonlinearity on the 3/2-padded
# grid), in the order of operations of the environment's own fourier_nonlinear_op.

_AA = 3 / 2
_NONLINEAR: dict[str, tuple[Callable[[Any], Any], Callable[[np.ndarray], np.ndarray]]] = {
    "burgers": (lambda e: -0.5j * e.domain_wavenumbers * (1 / _AA), lambda s: s**2),
    "allen_cahn": (lambda e: -e.potential_constant * (1 / _AA), lambda s: s**3),
    "cahn_hilliard": (lambda e: -e.diffusivity_constant * e.domain_wavenumbers**2 * (1 / _AA), lambda s: s**3),
    "fisher": (lambda e: e.reaction_constant * (1 / _AA), lambda s: s * (1 - s)),
    "ginzburg_landau": (lambda e: -(1 / _AA), lambda s: s**3),
    "korteweg_de_vries": (lambda e: 3j * e.domain_wavenumbers * (1 / _AA), lambda s: s**2),
    "kuramoto_sivashinsky": (lambda e: -0.5j * e.domain_wavenumbers * (1 / _AA), lambda s: s**2),
}


class ControlgymModel:
    """A controlgym environment as a soc model (module docstring).

    Parameters
    ----------
    env : controlgym environment
        Built with its noise off (:func:`make_controlgym` does that).
    env_id : str
    noise_cov, random_init_state_cov : float
        The environment's noise statistics (linear systems; its constructor's defaults), which
        the environment itself was built without.

    Attributes
    ----------
    env : the environment (never stepped by the model: its ``state`` stays the initial one)
    batched : bool
        False when the nonlinear term is evaluated row by row (module docstring).
    n_steps : int
        The environment's episode length.
    Q, R, S : ndarray
        (n_x, n_x), (n_u, n_u), (n_x, n_u): the environment's stage-cost weights.
    n_w, n_z : int
        Linear systems: disturbance channels (B1's columns) and performance outputs (C1's rows).
    B1, C1, D11, D12, D21 : ndarray
        Linear systems: the environment's matrices (discrete time).
    noise_cross_cov : ndarray
        Linear systems: (n_w, n_y) ``E[w_k v_k']`` of the environment's noise.
    measurement_floor : float
        Linear systems: the variance of the independent sensor noise added to
        ``noise_cov D21 D21'`` (0 when that is positive definite; module docstring).
    target : ndarray
        PDEs: (n_x,) the environment's target state.
    """

    input_name = "actuator"

    def __init__(self, env: Any, env_id: str, noise_cov: float = 0.1, random_init_state_cov: float = 0.1) -> None:
        self.env = env
        self.env_id = env_id
        self.n_x, self.n_u, self.n_y = int(env.n_state), int(env.n_action), int(env.n_observation)
        self.dt = float(env.sample_time)
        self.C = np.asarray(env.C, dtype=float)
        self.state_name = f"{env_id} state"
        self.batched = True
        self.n_steps = int(env.n_steps)
        self.Q = np.asarray(env.Q, dtype=float)
        self.R = np.asarray(env.R, dtype=float)
        self.S = np.asarray(env.S, dtype=float) if hasattr(env, "S") else np.zeros((self.n_x, self.n_u))
        self._B1 = None
        if env.category == "linear":
            self._A, self._B = np.asarray(env.A, dtype=float), np.asarray(env.B2, dtype=float)
            self._x0 = np.asarray(env.init_state, dtype=float).reshape(self.n_x).copy()
            self._benchmark_noise(env, float(noise_cov), float(random_init_state_cov))
        else:
            self._x0 = np.asarray(env.state, dtype=float).copy()
            self.target = np.asarray(env.target_state, dtype=float).reshape(self.n_x).copy()
            self._pde_metadata(env)
            if hasattr(env, "A") and hasattr(env, "B2"):  # a linear PDE stepped by its exact matrix
                self._A, self._B = np.asarray(env.A, dtype=float), np.asarray(env.B2, dtype=float)
            else:
                self._A = None
                self._etdrk4_setup(env)
        if np.isfinite(env.action_limit):
            self.u_lower = np.full(self.n_u, -float(env.action_limit))
            self.u_upper = np.full(self.n_u, float(env.action_limit))

    def _benchmark_noise(self, env: Any, noise_cov: float, init_cov: float) -> None:
        """The linear system's disturbance channels, performance outputs and noise statistics."""
        self.B1, self.C1, self.D11, self.D12, self.D21 = (np.asarray(getattr(env, name), dtype=float)
                                                          for name in ("B1", "C1", "D11", "D12", "D21"))
        self._B1 = self.B1
        self.n_w, self.n_z = int(self.B1.shape[1]), int(self.C1.shape[0])
        self.noise_cov, self.random_init_state_cov = noise_cov, init_cov
        self.noise_cross_cov = noise_cov * self.D21.T
        Sigma_w = noise_cov * np.eye(self.n_w)
        self.measurement_floor = measurement_floor(self.C, self.B1, self.D21, Sigma_w, init_cov * np.eye(self.n_x))
        self._V = noise_cov * self.D21 @ self.D21.T + self.measurement_floor * np.eye(self.n_y)

    def _pde_metadata(self, env: Any) -> None:
        x = np.asarray(env.domain_coordinates, dtype=float)
        self.coords_unit = "1"  # controlgym's domains are nondimensional
        if x.shape == (self.n_x,):
            self.coords = x
            grid = x
        else:  # two fields (wave: u and du/dt; schrodinger: real and imaginary part) on one grid
            half = x.shape[0]
            self.grid_shape = (2, half)
            self.coords = np.column_stack([np.repeat([0.0, 1.0], half), np.tile(x, 2)])
            grid = np.tile(x, 2)
        support = np.asarray(env.control_sup, dtype=float)
        centres = [grid[support[:, i] != 0].mean() if support[:, i].any() else np.nan for i in range(self.n_u)]
        self.input_names = [f"actuator@{c:.3f}" for c in centres]
        self.output_names = [f"sensor@{grid[np.flatnonzero(row)[0]]:.3f}" if row.any() else f"y{i}"
                             for i, row in enumerate(self.C)]

    # -- ETDRK4 (Kassam & Trefethen), as controlgym's PDE.step, batched --------------------------

    def _etdrk4_setup(self, env: Any) -> None:
        L = env._compute_fourier_linear_op()
        h = env.integration_time
        self._E = np.exp(h * L)
        self._E2 = np.exp(h * L / 2)
        M = 32
        r = np.exp(1j * np.pi * (np.arange(1, M + 1) - 0.5) / M)
        LR = h * L[:, np.newaxis] + r[np.newaxis, :]
        self._Q = h * np.real(np.mean((np.exp(LR / 2) - 1) / LR, axis=1))
        self._f1 = h * np.real(np.mean((-4 - LR + np.exp(LR) * (4 - 3 * LR + LR**2)) / LR**3, axis=1))
        self._f2 = h * np.real(np.mean((2 + LR + np.exp(LR) * (-2 + LR)) / LR**3, axis=1))
        self._f3 = h * np.real(np.mean((-4 - 3 * LR - LR**2 + np.exp(LR) * (4 - LR)) / LR**3, axis=1))
        self._substeps = int(env.sample_time // env.integration_time)
        self._m = int(env.n_state / 2) + 1
        self._n_aa = int(env.n_state * _AA)
        self._F = np.fft.rfft(env.control_sup, axis=0)  # (m, n_u): the control's Fourier image
        self._env_op = env._compute_fourier_nonlinear_op()
        entry = _NONLINEAR.get(self.env_id)
        if entry is not None:
            self._coef, self._g = entry[0](env), entry[1]
            v = np.fft.rfft(self._x0 + 0.1 * np.cos(np.arange(self.n_x)))[None, :]
            mine = self._nonlinear(v)[0]
            theirs = self._env_op(v[0], np.zeros(self.n_u))
            scale = max(np.abs(theirs).max(), 1e-300)
            self.batched = bool(np.abs(mine - theirs).max() <= 1e-12 * scale)
        else:
            self.batched = False

    def _nonlinear(self, v: np.ndarray) -> np.ndarray:
        """N(v) of every row of ``v`` (B, m), without the control term."""
        if not self.batched:
            zero = np.zeros(self.n_u)
            return np.stack([self._env_op(row, zero) for row in v])
        s = _AA * np.fft.irfft(v, n=self._n_aa, axis=-1)
        return self._coef * np.fft.rfft(self._g(s), axis=-1)[:, : self._m]

    def _step_etdrk4(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        E, E2, Q, f1, f2, f3 = self._E, self._E2, self._Q, self._f1, self._f2, self._f3
        forcing = u @ self._F.T  # (B, m), the same at every substep (the control is held)
        v = np.fft.rfft(x, axis=-1)
        for _ in range(self._substeps):
            Nv = self._nonlinear(v) + forcing
            a = E2 * v + Q * Nv
            Na = self._nonlinear(a) + forcing
            b = E2 * v + Q * Na
            Nb = self._nonlinear(b) + forcing
            c = E2 * a + Q * (2 * Nb - Nv)
            Nc = self._nonlinear(c) + forcing
            v = E * v + Nv * f1 + 2 * (Na + Nb) * f2 + Nc * f3
        return np.fft.irfft(v, n=self.n_x, axis=-1)

    # -- the black box ------------------------------------------------------------------------

    def initial_state(self) -> np.ndarray:
        return self._x0.copy()

    def step(self, x: np.ndarray, u: np.ndarray, k: int, w: np.ndarray | None = None) -> np.ndarray:
        """``(B, n_x), (B, n_u) -> (B, n_x)``; linear systems add ``w B1'`` for ``w`` (B, n_w), if given."""
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        if w is not None and self._B1 is None:
            raise ModelError(f"controlgym {self.env_id}: step() takes a disturbance w only on the linear systems")
        if self._A is not None:
            out = x @ self._A.T + u @ self._B.T
            if w is not None:
                out += np.asarray(w, dtype=float) @ self._B1.T
            return out
        return self._step_etdrk4(x, u)

    def performance(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``(B, n_x), (B, n_u) -> (B, n_z)``: ``z = x C1' + u D12'`` (linear systems)."""
        if self._B1 is None:
            raise ModelError(f"controlgym {self.env_id}: performance() is defined on the linear systems only")
        return np.asarray(x, dtype=float) @ self.C1.T + np.asarray(u, dtype=float) @ self.D12.T

    def initial_spread(self) -> np.ndarray:
        """``(n_x, n_x)`` factor F of the initial covariance ``F F' = random_init_state_cov I`` (linear systems)."""
        if self._B1 is None:
            raise ModelError(f"controlgym {self.env_id}: initial_spread() is defined on the linear systems only")
        return np.sqrt(self.random_init_state_cov) * np.eye(self.n_x)

    def default_noise(self) -> dict:
        """The environment's noise statistics in soc's terms (module docstring; linear systems)."""
        if self._B1 is None:
            return {}
        return {"process_cov": self.noise_cov, "measurement_cov": self._V.tolist(), "initial_cov": "model"}

    def default_cost(self) -> dict:
        """The environment's own stage cost in the cost language: what ``cost: {}`` states.

        Linear systems: ``sum_{k<N} z_k' z_k + u_k' (R - D12'D12) u_k`` = the environment's H2
        cost, minus its total reward (``performance_weight`` 1 weighs the sum of squares of z, not
        its mean; no state weight; ``control_weight`` the part of R that ``D12'D12`` lacks: ac1,
        ac6, ac8). PDEs: ``(x - target)' Q (x - target) + u' R u`` with ``Q = Q_weight I``,
        ``R = R_weight I``: ``state_weight = Q_weight n_x`` (the state term is a mean over the
        states), ``control_weight = R_weight``, ``target`` the environment's (soc charges the
        states ``x_1 .. x_N``, the environment ``x_0 .. x_{N-1}``).
        """
        common = {"hold_start": 0.0, "transient_weight": 1.0, "hold_weight": 1.0, "covariance_weight": 0.0}
        if self._B1 is not None:
            extra = self.R - self.D12.T @ self.D12
            control = 0.0 if not np.any(np.abs(extra) > 1e-14 * max(np.abs(self.R).max(), 1e-300)) else extra.tolist()
            return {"target": 0.0, "state_weight": 0.0, "performance_weight": 1.0, "performance_target": 0.0,
                    "control_weight": control, **common}
        target = self.target
        return {"target": float(target[0]) if np.all(target == target[0]) else target.tolist(),
                "state_weight": float(self.Q[0, 0]) * self.n_x, "control_weight": float(self.R[0, 0]), **common}

    benchmark_cost = default_cost   # the name the benchmark table used first

    def observe(self, x: np.ndarray) -> np.ndarray:
        """``(B, n_x) -> (B, n_y)``: ``X C'``."""
        return np.asarray(x, dtype=float) @ self.C.T

