"""A template plugin model: a 1-D reaction-diffusion rod (copy this file to start your own).

The physics, on a rod ``0 <= s <= 1`` with insulated ends::

    dc/dt = D d2c/ds2 - k c - g c^3 + sum_i b_i(s) u_i(t)

``c`` is the field (a temperature or a concentration), ``k c`` a linear loss, ``g c^3`` a mild
nonlinearity (so the linearization differs from one operating point to another), and ``b_i`` two
Gaussian actuators. Three point sensors read the field. 50 cells of width ``ds = 1/50``.

What soc needs from a model, and nothing more (docs/your-simulator.md explains each item):

- ``n_x``, ``n_u``, ``n_y`` (ints) and ``dt`` (seconds per step);
- ``initial_state() -> (n_x,)``;
- ``step(x, u, k) -> (B, n_x)`` for a *batch* of ``B`` states ``x (B, n_x)`` under commands
  ``u (B, n_u)``: one row per rollout, every row independent of the others, no noise (soc adds
  the noise), no state kept between calls;
- ``observe(x) -> (B, n_y)``, noise-free.

Everything else here is optional metadata for the plots and the task: ``coords``, labels, input
bounds and a ``default_cost()``.

Use it with ``configs/template_plugin.yaml``::

    model:
      factory: "../examples/template_plugin.py:make_model"   # a file, relative to the config
      params: {n: 50}
"""

import numpy as np
from scipy.linalg import solve_banded


class ReactionDiffusionRod:
    """The rod, batch-first and noise-free.

    Parameters
    ----------
    n : int
        Cells (the state dimension ``n_x``).
    D, k, g : float
        Diffusivity [1/s in units of the rod's length squared], linear loss [1/s], cubic loss.
    dt : float
        Seconds per step.
    actuators, sensors : sequences of float
        Positions in ``[0, 1]`` of the actuators' centres and of the point sensors.
    width : float
        Standard deviation of each actuator's Gaussian footprint.
    """

    def __init__(self, n=50, D=0.05, k=0.2, g=0.1, dt=0.1, actuators=(0.25, 0.75),
                 sensors=(0.1, 0.5, 0.9), width=0.08):
        n = int(n)
        self.n_x, self.n_u, self.n_y, self.dt = n, len(actuators), len(sensors), float(dt)
        ds = 1.0 / n
        self.coords = (np.arange(n) + 0.5) * ds           # cell centres: plots and field maps
        self.k, self.g = float(k), float(g)

        # Implicit (backward Euler) diffusion and linear loss, so any dt is stable:
        # (I - dt D Lap + dt k) c_new = c + dt (reaction + input). Lap is the 3-point Laplacian
        # with zero-flux ends (the mirror cell equals the end cell). One banded matrix serves
        # every rollout, so the whole batch is solved at once as right-hand sides.
        a = D * dt / ds**2
        ab = np.zeros((3, n))
        ab[0, 1:] = -a                                    # super-diagonal
        ab[1, :] = 1 + 2 * a + dt * self.k
        ab[1, 0] -= a                                     # insulated ends
        ab[1, -1] -= a
        ab[2, :-1] = -a                                   # sub-diagonal
        self._ab = ab

        # Actuator footprints b_i(s), one row per actuator: (n_u, n_x).
        self._b = np.exp(-0.5 * ((self.coords[None, :] - np.asarray(actuators, float)[:, None]) / width) ** 2)
        self._sensors = np.minimum((np.asarray(sensors, float) * n).astype(int), n - 1)

        # Optional metadata (all of it may be left out).
        self.state_name, self.state_unit = "field", "a.u."
        self.coords_unit = "length"
        self.input_name = "actuator input"
        self.input_names = [f"actuator at {p:g}" for p in actuators]
        self.output_names = [f"sensor at {p:g}" for p in sensors]
        self.u_lower = np.full(self.n_u, -5.0)           # the actuators' limits
        self.u_upper = np.full(self.n_u, 5.0)

    def initial_state(self):
        """The rod starts at rest, ``c = 0`` everywhere: (n_x,)."""
        return np.zeros(self.n_x)

    def step(self, x, u, k):
        """One step of every rollout: ``x (B, n_x)``, ``u (B, n_u)`` -> ``(B, n_x)``.

        ``k`` is the time index of ``x`` (unused here: the rod does not change with time).
        The input term is a sum of elementwise products rather than ``u @ b``: a matrix product
        over the whole batch lets BLAS pick its kernel by the batch's size, so a row could round
        differently in another batch; elementwise arithmetic gives each rollout the same bits
        whatever batch it rides in (which keeps results identical across executors).
        """
        source = u[:, 0:1] * self._b[0]
        for i in range(1, self.n_u):
            source = source + u[:, i:i + 1] * self._b[i]
        rhs = x + self.dt * (source - self.g * x**3)
        # solve_banded wants the right-hand sides as columns: (n_x, B) in, (n_x, B) out.
        return solve_banded((1, 1), self._ab, rhs.T, check_finite=False).T.copy()

    def observe(self, x):
        """Point sensors: ``x (B, n_x)`` -> ``(B, n_y)``, C-ordered like every array soc gets."""
        return np.ascontiguousarray(x[:, self._sensors])

    def default_cost(self):
        """The task when the config's ``cost`` section leaves a key out (the config wins).

        Bring the whole rod to 1.0 by t = 4 s and hold it within +/- 0.1 until the end. The
        state term is a mean over the n_x cells of the squared error; the control term is
        ``control_weight * ||u||^2`` on the absolute command. With errors of ~0.01..0.1 and
        commands of ~1, a control_weight of 1e-4 keeps the command's price below the field's.
        """
        return {"target": 1.0, "hold_start": 4.0, "transient_weight": 0.01, "hold_weight": 1.0,
                "control_weight": 1e-4, "band": 0.1}


def make_model(**params):
    """The factory soc calls with ``model.params`` as keyword arguments."""
    return ReactionDiffusionRod(**params)
