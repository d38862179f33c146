"""The framework's view of a model: its calls checked, its optional metadata validated once."""

from __future__ import annotations

import copy
import hashlib
import inspect
import time
from typing import Any, Callable, Mapping

import numpy as np

from ..errors import ModelError, NumericalError, elide
from ..numerics import jit, threads

__all__ = ["CheckedModel", "check_step_args", "EXPECTED_DTYPE"]

# What a model's arrays may be: float64, or float32 (converted, and recorded as the model's precision).
EXPECTED_DTYPE = "float64 (or float32, converted and recorded as the model's precision)"


def check_step_args(label: str, x: Any, u: Any, n_x: int, n_u: int) -> None:
    """Refuse ``x``, ``u`` that are not ``(B, n_x)``, ``(B, n_u)``: the generic step-shape check
    (:class:`CheckedModel` applies it to every call; a built-in whose compiled kernel does not
    check bounds applies it too, for a direct call)."""
    if np.ndim(x) != 2 or np.shape(x)[1] != n_x or np.shape(u) != (np.shape(x)[0], n_u):
        raise ModelError(f"{label}: step expects x (B, {n_x}) and u (B, {n_u}), got {np.shape(x)} and {np.shape(u)}")


def _frozen(a: np.ndarray) -> np.ndarray:
    """A read-only view of ``a`` (no copy): what the model is given."""
    view = np.asarray(a).view()
    view.flags.writeable = False
    return view


def _sha256_of(a: np.ndarray) -> str:
    """sha256 of a C-contiguous array's bytes (hashlib releases the GIL on large buffers)."""
    return hashlib.sha256(a.reshape(-1).view(np.uint8)).hexdigest()


def _same_bits(a: np.ndarray, b: np.ndarray, block: int = 1 << 18) -> bool:
    """Whether two C-contiguous float64 arrays of one shape hold the same bits (NaN included),
    block by block (no boolean temporary of the whole)."""
    x, y = a.reshape(-1).view(np.uint64), b.reshape(-1).view(np.uint64)
    return all(np.array_equal(x[lo:lo + block], y[lo:lo + block]) for lo in range(0, x.size, block))


class CheckedModel:
    """A model wrapped with the framework's checks (shapes, dtype, finiteness, exceptions).

    The optional metadata of the model plugin interface is read and validated here, once, and
    exposed with its default when the model does not give it (docs/models.md).

    Every call is checked: the model is given read-only views of soc's arrays (a write into one
    is reported as the model's bug); what it returns must have the shape expected and dtype
    float64 or float32 (converted; :attr:`precision` records it), is made C-contiguous (results
    never depend on the layout a model returns) and must be finite. The first ``step`` call is
    repeated once: a model whose two identical calls differ is refused unless it declares
    ``stochastic = True``. The seconds inside ``step`` and ``observe`` are counted
    (:attr:`model_seconds`).

    Parameters
    ----------
    inner : object
        Anything with the attributes and methods of :class:`~soc_cli.models.Model`.
    label : str
        How messages name the model (``heat1d`` or the factory string).
    spec : mapping, optional
        The ``model`` section the model was built from (kept as a plain dict in :attr:`spec`).
    base_dir : str, optional
        The directory the factory was resolved against (the config file's), or None.

    Attributes
    ----------
    n_x, n_u, n_y : int
    dt : float
    coords : ndarray or None
        ``(n_x,)`` positions, or ``(n_x, d)`` with ``coords[i]`` the point of state ``i``;
        read-only.
    grid_shape : tuple of int or None
        The grid the state reshapes to in C order (``prod(grid_shape) == n_x``).
    state_name, state_unit, input_name, coords_unit : str
        Labels for plots and artifacts; defaults ``"state"``, ``""``, ``"input"`` and ``"m"``
        with coords, ``"index"`` without.
    u_lower, u_upper : ndarray or None
        ``(n_u,)`` input bounds (may be infinite); read-only.
    input_names, output_names : list of str
        ``n_u`` and ``n_y`` names; defaults ``u0, u1, ...`` and ``y0, y1, ...``.
    stochastic : bool
        The model's optional attribute ``stochastic`` (default False): its ``step`` draws noise
        of its own, so two identical calls may differ (not checked for determinism).
    n_w : int or None
        The model's optional attribute ``n_w``: its disturbance channels. A model that declares
        it accepts ``step(x, u, k, w)`` with ``w`` of shape ``(B, n_w)`` or None (no
        disturbance); None: the process noise enters at the inputs (docs/design.md).
    seeded : bool
        A stochastic model whose ``step`` takes a keyword ``seeds``: soc gives it ``seeds`` (B,)
        uint64, one per rollout and the same at every step of that rollout, so that its runs are
        reproducible; the model draws row ``b``'s noise of step ``k`` from ``(seeds[b], k)``
        (docs/models.md). Callers pass ``step(x, u, k, seeds=...)`` only to a seeded model.
    spec : dict or None
        The plain ``model`` section, so that ``build_model(m.spec, base_dir=m.base_dir)``
        rebuilds the same model (in a worker process, say).
    base_dir : str or None
    """

    def __init__(self, inner: Any, label: str, *, spec: Mapping[str, Any] | None = None,
                 base_dir: str | None = None) -> None:
        self.inner = inner
        self.label = label
        self.spec = copy.deepcopy(dict(spec)) if spec is not None else None
        self.base_dir = base_dir
        for attr in ("n_x", "n_u", "n_y"):
            value = getattr(inner, attr, None)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
                raise ModelError(f"model {label}: attribute {attr} must be a positive integer, got {value!r}")
        dt = getattr(inner, "dt", None)
        if isinstance(dt, bool) or not isinstance(dt, (int, float, np.floating)) or not np.isfinite(dt) or dt <= 0:
            raise ModelError(f"model {label}: attribute dt must be a positive finite number, got {dt!r}")
        for name in ("initial_state", "step", "observe"):
            if not callable(getattr(inner, name, None)):
                raise ModelError(f"model {label}: has no method {name}() (see the model plugin interface in docs/models.md)")
        self.n_x, self.n_u, self.n_y, self.dt = int(inner.n_x), int(inner.n_u), int(inner.n_y), float(dt)
        self._last_k: int | None = None  # time of the state observe() is given, for messages
        self._precision: dict[str, np.dtype] = {}   # per call: the coarsest float type it returned
        self._seconds = 0.0                          # inside step and observe (model_seconds)
        self._cpu_seconds = 0.0                      # this thread's CPU time there (model_cpu_seconds)
        self.stochastic = self._flag("stochastic")
        self.n_w = self._disturbance_channels()
        self._spread: np.ndarray | None = None      # initial_spread(), checked on first use
        self.seeded = self.stochastic and self._takes_seeds(inner.step)
        self._deterministic_checked = False          # the first step is repeated once to check
        self._pending: tuple | None = None           # (result, call, k) of a step(finite_later=True)
        x0 = self._call("initial_state()", inner.initial_state)
        self._x0 = np.array(self._check(x0, (self.n_x,), "initial_state()", None, "initial_state"))  # soc's own copy
        self._x0.setflags(write=False)

        self.coords = self._coords()
        self.grid_shape = self._grid_shape()
        self.state_name = self._text("state_name", "state")
        self.state_unit = self._text("state_unit", "")
        self.input_name = self._text("input_name", "input")
        self.coords_unit = self._text("coords_unit", "m" if self.coords is not None else "index")
        if self.coords is None and getattr(inner, "coords_unit", None) is not None:
            raise ModelError(f"model {label}: optional attribute coords_unit is given but coords is not "
                             "(without coords the states are plotted by index)")
        self.u_lower = self._bounds("u_lower")
        self.u_upper = self._bounds("u_upper")
        if self.u_lower is not None and self.u_upper is not None and (self.u_lower > self.u_upper).any():
            raise ModelError(f"model {label}: optional attributes u_lower and u_upper: u_lower must not "
                             f"exceed u_upper, got {elide(self.u_lower)} and {elide(self.u_upper)}")
        self.input_names = self._names("input_names", self.n_u, "input", "u")
        self.output_names = self._names("output_names", self.n_y, "output", "y")

    # -- optional metadata, validated once ----------------------------------------------------

    def _bad(self, name: str, expected: str, got: str) -> ModelError:
        return ModelError(f"model {self.label}: optional attribute {name} must be {expected}, got {got}")

    def _float_array(self, name: str, expected: str) -> np.ndarray | None:
        value = getattr(self.inner, name, None)
        if value is None:
            return None
        try:
            arr = np.array(value, dtype=float)  # a copy: frozen below without freezing the model's own
        except (TypeError, ValueError):
            raise self._bad(name, expected, f"{type(value).__name__} {elide(value)}") from None
        arr.setflags(write=False)
        return arr

    def _coords(self) -> np.ndarray | None:
        expected = f"finite floats of shape ({self.n_x},) or ({self.n_x}, d) with d >= 1"
        arr = self._float_array("coords", expected)
        if arr is None:
            return None
        if not (arr.shape == (self.n_x,) or (arr.ndim == 2 and arr.shape[0] == self.n_x and arr.shape[1] >= 1)):
            raise self._bad("coords", expected, f"shape {arr.shape}")
        if not np.isfinite(arr).all():
            raise self._bad("coords", expected, "non-finite values")
        return arr

    def _grid_shape(self) -> tuple[int, ...] | None:
        value = getattr(self.inner, "grid_shape", None)
        if value is None:
            return None
        expected = f"a tuple of positive integers whose product is n_x = {self.n_x}"
        if isinstance(value, (str, bytes)) or not isinstance(value, (tuple, list)) or not value or not all(
            isinstance(n, (int, np.integer)) and not isinstance(n, bool) and n > 0 for n in value
        ):
            raise self._bad("grid_shape", expected, elide(value))
        shape = tuple(int(n) for n in value)
        if int(np.prod(shape)) != self.n_x:
            raise self._bad("grid_shape", expected, f"{shape} (product {int(np.prod(shape))})")
        if self.coords is not None and self.coords.ndim == 2 and self.coords.shape[1] != len(shape):
            raise ModelError(
                f"model {self.label}: optional attribute coords must have shape ({self.n_x}, {len(shape)}) "
                f"to match grid_shape {shape}, got {self.coords.shape}"
            )
        return shape

    def _flag(self, name: str) -> bool:
        value = getattr(self.inner, name, False)
        if not isinstance(value, (bool, np.bool_)):
            raise self._bad(name, "True or False (True: step() draws noise of its own)",
                            f"{elide(value)} ({type(value).__name__})")
        return bool(value)

    def _disturbance_channels(self) -> int | None:
        value = getattr(self.inner, "n_w", None)
        if value is None:
            return None
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
            raise self._bad("n_w", "a positive integer (the disturbance channels of step(x, u, k, w)) or None",
                            f"{elide(value)} ({type(value).__name__})")
        return int(value)

    @staticmethod
    def _takes_seeds(step: Callable[..., Any]) -> bool:
        """Whether ``step`` accepts a keyword ``seeds`` (or any keyword)."""
        try:
            params = inspect.signature(step).parameters.values()
        except (TypeError, ValueError):
            return False
        return any(p.name == "seeds" and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)
                   or p.kind is p.VAR_KEYWORD for p in params)

    def _text(self, name: str, default: str) -> str:
        value = getattr(self.inner, name, None)
        if value is None:
            return default
        if not isinstance(value, str):
            raise self._bad(name, "a string", f"{value!r} ({type(value).__name__})")
        return str(value)

    def _bounds(self, name: str) -> np.ndarray | None:
        expected = f"floats of shape ({self.n_u},) (one per input; +-inf for none)"
        arr = self._float_array(name, expected)
        if arr is None:
            return None
        if arr.shape != (self.n_u,):
            raise self._bad(name, expected, f"shape {arr.shape}")
        if np.isnan(arr).any():
            raise self._bad(name, expected, "NaN")
        return arr

    def _names(self, name: str, n: int, what: str, prefix: str) -> list[str]:
        value = getattr(self.inner, name, None)
        if value is None:
            return [f"{prefix}{i}" for i in range(n)]
        expected = f"a list of {n} strings (one per {what})"
        if isinstance(value, (str, bytes)) or not isinstance(value, (list, tuple, np.ndarray)):
            raise self._bad(name, expected, f"{elide(value)} ({type(value).__name__})")
        names = list(value)
        if len(names) != n or not all(isinstance(s, str) for s in names):
            raise self._bad(name, expected, f"{elide(names)}")
        return [str(s) for s in names]

    # -- the checked black box ----------------------------------------------------------------

    def _call(self, what: str, fn: Callable[..., Any], *args: Any, k: int | None = None,
              inputs: tuple[tuple[str, np.ndarray], ...] = (), step_k: int | None = None) -> Any:
        """``fn(*args)``; a model's own exception becomes a ModelError that names the call ``what``.
        ``k`` (observe, whose call has none): the time of the state, named also in a ModelError
        the model raises itself (a command model's). ``inputs``: the arrays ``(name, array)`` given
        to the model as read-only views, so that a write into one is named as the model's bug
        (at ``k``, or at step's ``step_k``, which ``what`` already names otherwise)."""
        try:
            return fn(*args)
        except ModelError as err:
            if k is None:
                raise
            raise ModelError(f"{err} (at k={k})") from err
        except Exception as err:  # a plugin's own failure is bad input, not our bug
            at = "" if k is None else f" at k={k}"
            if inputs and isinstance(err, ValueError) and "read-only" in str(err):
                written = self._written(fn, args, inputs)
                call = what.split("(", 1)[0]
                when = at or ("" if step_k is None else f" at k={step_k}")
                if written:
                    raise ModelError(f"model {self.label}: {call}() wrote into its input {' and '.join(written)}{when}; "
                                     "it must return a new array") from err
                raise ModelError(f"model {self.label}: {what}{at} raised {type(err).__name__}: {err} (its inputs "
                                 f"{' and '.join(n for n, _ in inputs)} are read-only: it must return a new array)"
                                 ) from err
            raise ModelError(f"model {self.label}: {what}{at} raised {type(err).__name__}: {err}") from err

    @staticmethod
    def _written(fn: Callable[..., Any], args: tuple, inputs: tuple[tuple[str, np.ndarray], ...]) -> list[str]:
        """Which of ``inputs`` the model writes into: the call repeated on writable copies (only
        after it failed on a read-only input), the copies compared with the originals."""
        if len(inputs) == 1:
            return [inputs[0][0]]
        copies = [np.array(a) for _, a in inputs]
        given = list(args)   # each read-only view replaced by a writable copy of its input
        for pos, a in enumerate(args):
            for (_, original), c in zip(inputs, copies):
                if isinstance(a, np.ndarray) and np.may_share_memory(a, original):
                    given[pos] = c
                    break
        try:
            fn(*given)
        except Exception:
            pass
        return [name for (name, a), c in zip(inputs, copies) if not np.array_equal(a, c, equal_nan=True)]

    def _timed(self, what: str, fn: Callable[..., Any], *args: Any, k: int | None = None,
               inputs: tuple[tuple[str, np.ndarray], ...] = (), step_k: int | None = None) -> Any:
        """:meth:`_call`, its wall seconds added to :attr:`model_seconds`."""
        t0, c0, h0 = time.perf_counter(), time.thread_time(), threads.helper_cpu_seconds()
        try:
            return self._call(what, fn, *args, k=k, inputs=inputs, step_k=step_k)
        finally:
            self._seconds += time.perf_counter() - t0
            self._cpu_seconds += time.thread_time() - c0 + threads.helper_cpu_seconds() - h0

    def _check(self, out: Any, shape: tuple[int, ...], what: str, k: int | None, call: str,
               inputs: tuple[np.ndarray, ...] = (), finite: bool = True) -> np.ndarray:
        """The model's result as soc uses it: a C-contiguous, writable float64 array of its own.

        float32 is accepted and converted; the coarsest float type each call returned is kept
        (:attr:`precision`). Any other dtype is refused. The layout is normalized (a Fortran-
        ordered ``x[:, idx]`` is copied to C order), so results never depend on it; a result
        that is read-only or shares memory with the model's inputs is copied. ``finite`` False:
        the finiteness test is the caller's (:meth:`confirm_finite`).
        """
        if not isinstance(out, np.ndarray):
            raise ModelError(f"model {self.label}: {what} must return a numpy array of shape {shape}, got {type(out).__name__}")
        if out.shape != shape:
            raise ModelError(f"model {self.label}: {what} returned shape {out.shape}, expected {shape}")
        dtype = out.dtype
        if dtype != np.float64:
            if dtype.kind != "f" or dtype.itemsize < 4:
                raise ModelError(f"model {self.label}: {what} returned dtype {dtype}, expected {EXPECTED_DTYPE}")
            if dtype.itemsize == 4:
                self._precision[call] = np.dtype(np.float32)
        self._precision.setdefault(call, np.dtype(np.float64))
        arr = np.ascontiguousarray(out, dtype=np.float64)     # no copy for a C-ordered float64 result
        if arr is out and (not arr.flags.writeable or any(np.may_share_memory(arr, a) for a in inputs)):
            arr = arr.copy()
        if finite and not jit.all_finite(arr):      # one compiled pass, no boolean temporary
            raise self._nonfinite(what, k)
        return arr

    def _nonfinite(self, what: str, k: int | None) -> NumericalError:
        where = f" at k={k}" if k is not None else ""
        return NumericalError(f"model {self.label}: {what} returned non-finite values{where} "
                              "(the simulation diverged; try smaller controls, bounds or noise)")

    def confirm_finite(self, out: np.ndarray, proof: Any = None) -> None:
        """The finiteness test of the last ``step(..., finite_later=True)``'s result ``out``,
        which that call left to its caller: the same NumericalError as :meth:`step` raises.

        ``proof``: what the caller's own pass over ``out`` showed. True: that pass tested every
        element (:func:`~soc_cli.numerics.jit.copy_finite`); an array, or a list of arrays: reductions
        of ``out`` in which every non-finite element shows as a non-finite value (a sum over
        elements: an infinity stays one or meets its opposite in a NaN; a NaN stays one). A
        proof that holds shows ``out`` finite with no pass of its own; one that does not (False,
        a non-finite value, or a sum of finite values that overflowed) calls for the test itself.
        """
        pending, self._pending = self._pending, None
        if pending is None or pending[0] is not out:
            raise RuntimeError("CheckedModel.confirm_finite: not the result of the last step(..., finite_later=True)")
        if proof is True:
            return
        if proof is not None and proof is not False:
            parts = proof if isinstance(proof, (list, tuple)) else [proof]
            if all(bool(np.isfinite(p).all()) for p in parts):
                return
        if not jit.all_finite(out):
            raise self._nonfinite(pending[1], pending[2])

    # -- what the model is: its precision, its determinism, its time ----------------------------

    @property
    def precision(self) -> float:
        """The model's machine epsilon: that of the coarsest float type its ``initial_state``,
        ``step`` and ``observe`` returned (float64: 2.2e-16; float32: 1.2e-7).

        What soc computes with is float64 either way; the round-off floor of the order selection
        and the impulse advice scale with this. When ``step`` or ``observe`` has not been called
        in this process yet (its rollouts ran on an executor's workers), one probe call of each
        on the initial state and the control nearest zero within the bounds finds it out.
        """
        return float(np.finfo(self.precision_dtype).eps)

    @property
    def precision_dtype(self) -> np.dtype:
        """The coarsest float type the model returned (float64 or float32); see :attr:`precision`."""
        if "step" not in self._precision or "observe" not in self._precision:
            u0 = np.zeros(self.n_u)
            if self.u_lower is not None:
                u0 = np.maximum(u0, self.u_lower)
            if self.u_upper is not None:
                u0 = np.minimum(u0, self.u_upper)
            self.observe(self.step(self._x0[None], u0[None], 0))
        return max(self._precision.values(), key=lambda d: np.finfo(d).eps)

    @property
    def model_seconds(self) -> float:
        """Wall seconds spent inside the model's ``step`` and ``observe`` in this process so far
        (its rollouts on an executor's workers: :meth:`~soc_cli.executors.Executor.model_seconds`)."""
        return self._seconds

    @property
    def model_cpu_seconds(self) -> float:
        """CPU seconds inside ``step`` and ``observe``: the calling thread's and, for a built-in
        model's step split over threads (:mod:`.threads`), its helper threads' (a benchmark's
        measure on a shared machine, where wall time includes waiting for a core)."""
        return self._cpu_seconds

    def seconds_since(self, mark: float) -> float:
        """Seconds inside the model since ``mark``, an earlier :attr:`model_seconds`."""
        return self._seconds - mark

    def _check_deterministic(self, out: np.ndarray, args: tuple, inputs: tuple, k: int, what: str) -> None:
        """The first ``step`` call repeated once: a model that is not a function of ``(x, u, k)``
        (it draws noise of its own, or keeps a state between calls) is refused unless it
        declares ``stochastic = True``."""
        self._deterministic_checked = True
        # The first result's bits kept as a hash, not a copy (at 10^6 states a copy is 0.4 GB
        # more at the stage's first step, its peak): the repeat is compared with the first
        # result itself, or with the hash when the model returned one buffer of its own for both
        digest = _sha256_of(out)
        again = self._timed(what, self.inner.step, *args, inputs=inputs, step_k=k)
        again = self._check(again, out.shape, what, k, "step", tuple(a for _, a in inputs))
        if np.may_share_memory(again, out):
            if _sha256_of(again) != digest:
                raise self._not_deterministic(k, "(the model wrote both into one buffer of its own: by how much "
                                                 "is not known)")
            return
        if not _same_bits(out, again):
            diff = float(np.max(np.abs(out - again)))
            scale = float(np.max(np.abs(out)))
            rel = f" (relative {diff / scale:.2g})" if scale > 0 else ""
            raise self._not_deterministic(k, f"by up to {diff:.3g}{rel}")

    def _not_deterministic(self, k: int, how: str) -> ModelError:
        return ModelError(
            f"model {self.label} is not deterministic: two identical step() calls at k={k} differ {how}; "
            "soc needs step(x, u, k) to be a function of its arguments; declare stochastic = True if it "
            "draws its own noise"
        )

    def initial_state(self) -> np.ndarray:
        return self._x0.copy()

    def step(self, x: np.ndarray, u: np.ndarray, k: int, w: np.ndarray | None = None,
             seeds: np.ndarray | None = None, *, finite_later: bool = False) -> np.ndarray:
        """``(B, n_x), (B, n_u) -> (B, n_x)``; checked. The model is given read-only views of
        ``x`` and ``u`` (and ``w``).

        ``finite_later``: every check but the finiteness of the result, which the caller makes
        with :meth:`confirm_finite` before it uses the result for anything but the pass that
        gives the proof (evaluate's sweep: at 10^6 states the test is a pass over 0.4 GB a step).

        ``w`` ``(B, n_w)``: the disturbance of a model that declares ``n_w`` (None: none; the
        model is then called ``step(x, u, k, None)``). A model without ``n_w`` is called
        ``step(x, u, k)`` as always, and given a ``w`` is refused. ``seeds`` (B,) uint64: a
        rollout's seed, given to a :attr:`seeded` model's ``step`` as the keyword ``seeds``
        (ignored by any other model).
        """
        check_step_args(f"model {self.label}", x, u, self.n_x, self.n_u)
        if not np.isfinite(u).all():
            raise NumericalError(
                f"the controls given to model {self.label} at k={k} are not finite "
                "(a corrupt upstream artifact, or gains that blew up; rerun the stage that made them)"
            )
        what = f"step(x, u, k={k})"
        if self.n_w is None:
            if w is not None:
                raise ModelError(f"model {self.label}: step was given a disturbance w, but the model declares no n_w")
            args, inputs = (_frozen(x), _frozen(u), k), (("x", x), ("u", u))
        else:
            if w is not None:
                if np.shape(w) != (np.shape(x)[0], self.n_w):
                    raise ModelError(f"model {self.label}: step expects w (B, {self.n_w}), got {np.shape(w)}")
                inputs = (("x", x), ("u", u), ("w", w))
                args = (_frozen(x), _frozen(u), k, _frozen(w))
            else:
                args, inputs = (_frozen(x), _frozen(u), k, None), (("x", x), ("u", u))
            what = f"step(x, u, k={k}, w)"
        fn = self.inner.step
        if self.seeded and seeds is not None:
            seeds = np.asarray(seeds, dtype=np.uint64)
            if seeds.shape != (np.shape(x)[0],):
                raise ValueError(f"CheckedModel.step: seeds must have shape ({np.shape(x)[0]},), got {seeds.shape}")
            inner_step, given = fn, _frozen(seeds)
            fn = lambda *a: inner_step(*a, seeds=given)  # noqa: E731
        out = self._timed(what, fn, *args, inputs=inputs, step_k=k)
        self._last_k = k + 1  # observe() has no k; name the time of the state it is given
        out = self._check(out, x.shape, what, k, "step", tuple(a for _, a in inputs), finite=not finite_later)
        if not self._deterministic_checked and not self.stochastic:
            self._check_deterministic(out, args, inputs, k, what)    # its repeat is checked whole
        self._pending = (out, what, k) if finite_later else None
        return out

    def stepped_to(self, k: int) -> None:
        """Record that the states ``observe()`` is given next are at time ``k``: what its error
        messages name. ``step`` records it itself; a wrapper that steps the rollouts elsewhere
        (:class:`~soc_cli.executors.SpreadModel`, on the executor's workers) calls this."""
        self._last_k = int(k)

    def observe(self, x: np.ndarray) -> np.ndarray:
        """``(B, n_x) -> (B, n_y)``; checked. Its errors name the time of the state it is given
        (from the last step or :meth:`stepped_to`), the model's own errors too. The model is
        given a read-only view of ``x``."""
        if np.ndim(x) != 2 or np.shape(x)[1] != self.n_x:
            raise ModelError(f"model {self.label}: observe expects x (B, {self.n_x}), got {np.shape(x)}")
        k = self._last_k
        pending = self._pending
        try:
            out = self._timed("observe(x)", self.inner.observe, _frozen(x), k=k, inputs=(("x", x),))
            return self._check(out, (x.shape[0], self.n_y), "observe(x)", k, "observe", (x,))
        except (ModelError, NumericalError):
            # observe given a step's result whose finiteness test is still to come
            # (step(finite_later=True)): a non-finite state is the step's error, as without the wait
            if pending is not None and np.may_share_memory(x, pending[0]) and not jit.all_finite(pending[0]):
                self._pending = None
                raise self._nonfinite(pending[1], pending[2]) from None
            raise

    def default_cost(self) -> dict | None:
        fn = getattr(self.inner, "default_cost", None)
        return dict(fn()) if callable(fn) else None

    def default_noise(self) -> dict | None:
        """The model's optional ``default_noise()``: noise keys for those the config leaves out
        (a dict; its keys and values are checked where the noise is resolved), or None."""
        fn = getattr(self.inner, "default_noise", None)
        if not callable(fn):
            return None
        value = self._call("default_noise()", fn)
        if not isinstance(value, Mapping):
            raise ModelError(f"model {self.label}: default_noise() must return a dict of noise keys, "
                             f"got {type(value).__name__}")
        return dict(value)

    @property
    def has_initial_spread(self) -> bool:
        """Whether the model offers ``initial_spread()``."""
        return callable(getattr(self.inner, "initial_spread", None))

    def initial_spread(self) -> np.ndarray:
        """The model's ``initial_spread()``: a factor ``F (n_x, r)`` of the initial state's
        covariance ``Sigma_0 = F F'`` (random initial profiles), checked once (float64 or
        float32, finite, ``r >= 1``) and kept read-only. ModelError when the model has none."""
        if self._spread is None:
            fn = getattr(self.inner, "initial_spread", None)
            if not callable(fn):
                raise ModelError(f"model {self.label}: noise.initial_cov is 'model', but the model has no method "
                                 "initial_spread() -> (n_x, r) (see docs/models.md)")
            out = self._call("initial_spread()", fn)
            if isinstance(out, np.ndarray) and out.ndim == 2 and out.shape[0] == self.n_x and out.shape[1] >= 1:
                shape = out.shape
            else:
                shape = (self.n_x, "r")
                raise ModelError(f"model {self.label}: initial_spread() must return an array of shape {shape} "
                                 f"with r >= 1, got {type(out).__name__} {np.shape(out)}")
            F = np.array(self._check(out, shape, "initial_spread()", None, "initial_spread"))
            F.setflags(write=False)
            self._spread = F
        return self._spread

    # -- the task's optional extras: performance outputs and regions ------------------------

    @property
    def has_performance(self) -> bool:
        """Whether the model offers performance outputs ``performance(x, u) -> (B, n_z)``."""
        return callable(getattr(self.inner, "performance", None))

    @property
    def n_z(self) -> int:
        """The number of performance outputs (one probe call on the initial state, once)."""
        if not self.has_performance:
            raise ModelError(f"model {self.label}: has no method performance(x, u) (see docs/models.md)")
        if getattr(self, "_n_z", None) is None:
            out = self._call("performance(x, u)", self.inner.performance, _frozen(self._x0[None]),
                             _frozen(np.zeros((1, self.n_u))))
            if not isinstance(out, np.ndarray) or out.ndim != 2 or out.shape[0] != 1 or out.shape[1] < 1:
                raise ModelError(f"model {self.label}: performance(x, u) must return an array of shape (B, n_z) "
                                 f"with n_z >= 1, got {getattr(out, 'shape', type(out).__name__)} for B = 1")
            self._n_z = int(out.shape[1])
        return self._n_z

    def performance(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``(B, n_x), (B, n_u) -> (B, n_z)``; checked as ``observe`` is."""
        check_step_args(f"model {self.label}", x, u, self.n_x, self.n_u)
        n_z = self.n_z
        k = self._last_k
        out = self._timed("performance(x, u)", self.inner.performance, _frozen(x), _frozen(u), k=k,
                          inputs=(("x", x), ("u", u)))
        return self._check(out, (x.shape[0], n_z), "performance(x, u)", k, "performance", (x, u))

    @property
    def regions(self) -> dict[str, np.ndarray]:
        """The model's optional ``regions`` (name -> mask or weights over the states), each as
        non-negative weights ``(n_x,)`` with a positive sum; validated on first use."""
        if getattr(self, "_regions", None) is None:
            raw = getattr(self.inner, "regions", None)
            if raw is None:
                self._regions = {}
                return self._regions
            expected = f"a mapping of names to masks or non-negative weights over the {self.n_x} states"
            if not hasattr(raw, "items"):
                raise self._bad("regions", expected, type(raw).__name__)
            out = {}
            for name, value in raw.items():
                try:
                    arr = np.asarray(value, dtype=float)
                except (TypeError, ValueError):
                    raise self._bad("regions", expected, f"{name!r}: not numbers") from None
                if not isinstance(name, str) or arr.shape != (self.n_x,):
                    raise self._bad("regions", expected, f"{name!r}: shape {arr.shape}")
                if not np.isfinite(arr).all() or (arr < 0).any() or not arr.sum() > 0:
                    raise self._bad("regions", expected, f"{name!r}: negative, non-finite or all-zero weights")
                arr.setflags(write=False)
                out[name] = arr
            self._regions = out
        return self._regions
