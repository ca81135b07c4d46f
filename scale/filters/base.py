"""One interface for the scale estimators: the four filters and the fixed-lag smoother.

:class:`ScaleEstimator` is the seam: a name in the registry, and ``run(problem) ->
ScaleHistory`` over the prepared measurements of one scale run
(:class:`scale.estimate.ScaleRun`). The paper's four filters share one loop
(:func:`scale.fusion.run_fusion`) and differ in one correction step (:class:`Estimator`,
below); the online fixed-lag smoother (:mod:`scale.filters.fixed_lag`) is a
ScaleEstimator with a ``run`` of its own. This module imports nothing of the scale module
above it.

Each filter turns a prior (``Y``, ``P``) and one sensor's measurement into a
posterior and a :class:`StepResult` with read-only diagnostics. The prediction is
shared (eqs. 1-4, in :mod:`scale.fusion`); only the correction differs. The SVSF
family keeps, per sensor, the previous posterior error ``E_{k-1|k-1}`` that its gain
uses (``gamma |e_post|``). That error is the measurement-space residual after the update,
``z - h(Y+)``; eqs. (24) and (28) write it with the sign of erratum 1 (docs/scale.md 2).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from enum import IntEnum
from typing import Any, ClassVar, Literal

import numpy as np

from mono_slam.datasets.errors import MonoSlamError
from mono_slam.datasets.ranges import bounded
from mono_slam.scale.kalman import joseph_update, solve_spd
from mono_slam.scale.model import wrap_angle


@dataclass(slots=True)
class Measurement:
    """``z`` measures ``H Y`` with noise covariance ``R``; ``angle_rows`` wrap to [-pi, pi)."""

    sensor: str  # "vision" or "imu"
    z: np.ndarray
    H: np.ndarray
    R: np.ndarray
    angle_rows: np.ndarray | None = None  # bool per measurement row, or None

    def residual(self, Y: np.ndarray) -> np.ndarray:
        """e = z - h(Y). Eqs. (15), (18), (21), (25) print ``Y_hat - Y_m``, which with
        ``Y+ = Y + K e`` would drive the state away from the measurement (docs/scale.md 1)."""
        e = self.z - self.H @ Y
        if self.angle_rows is not None:
            e[self.angle_rows] = wrap_angle(e[self.angle_rows])
        return e


@dataclass(slots=True)
class Prior:
    """What every correction needs, computed once: e, H P, S = H P H^T + R, the Kalman gain."""

    e: np.ndarray
    HP: np.ndarray
    HPHt: np.ndarray
    S: np.ndarray
    K_kf: np.ndarray  # P H^T S^-1
    S_inv_e: np.ndarray


@dataclass(slots=True)
class StepResult:
    """What one correction did. ``boundary_layer`` is the layer the gain used (a vector
    for SVSF and SVSF-EKF, ASVSF's full ``Psi_opt`` matrix, ``None`` for the EKF)."""

    Y: np.ndarray
    P: np.ndarray
    innovation: np.ndarray
    S: np.ndarray  # innovation covariance H P H^T + R
    boundary_layer: np.ndarray | None
    saturated: np.ndarray  # bool per measurement component
    posterior_error: np.ndarray | None  # z - h(Y+) (None for the EKF, which does not use it)
    nis: float  # e^T S^-1 e


CombinedReading = Literal["ekf-inside", "pi-weighted"]
PseudoInverse = Literal["weighted", "moore-penrose"]


@dataclass(frozen=True)
class SVSFParams:
    """SVSF family parameters (docs/scale.md 5-7 say why each value).

    - ``gamma`` (eq. 22; paper 0.5) and ``pi`` (eq. 30; paper 0.9);
    - ``psi_sigmas``: the SVSF's boundary layer psi per measurement component, in sigmas of
      that component's R (the paper gives no psi; 3 sigma);
    - ``psi_max_sigmas``: the ASVSF's bound on its optimal layer, in sigmas of R (the
      paper's "superior limit of incertitude", never printed; 20 sigma, above the 99th
      percentile of the optimal layer of a filter whose noise model is right);
    - ``combined``: the reading of the combined SVSF-EKF (eqs. 30-33): ``ekf-inside`` (the
      EKF exactly inside the layer, Pi-weighted outside) or ``pi-weighted`` (the EKF
      weighted by Pi inside, the SVSF force outside: the paper's lines 52 and 217);
    - ``pseudo_inverse``: how the SVSF family maps its measurement-space correction into
      the state: ``weighted`` (H+ = P H^T (H P H^T)^-1, our reading, docs/scale.md 5) or
      ``moore-penrose`` (the paper's literal H = I16: each measured state corrected by its
      own error component, lambda by a pseudo-measurement from the INS, :mod:`scale.pseudo`;
      numpy loop only).
    """

    gamma: float = bounded(0.5, 0.0)
    pi: float = bounded(0.9, 0.0, 1.0)
    psi_sigmas: float = 3.0
    psi_max_sigmas: float = 20.0
    combined: CombinedReading = "ekf-inside"
    pseudo_inverse: PseudoInverse = "weighted"


class Kernel(IntEnum):
    """The corrections the compiled loop (:func:`scale.fast.run_kernel`) has a branch for."""

    EKF = 0
    SVSF = 1
    SVSF_EKF = 2
    ASVSF = 3


class EstimatorFailedError(MonoSlamError):
    """One estimator could not run on these inputs (the others may: the run says which)."""


FILTERS: dict[str, type[ScaleEstimator]] = {}  # name -> class, in the order they were defined


class ScaleEstimator:
    """An estimator of the scale over one prepared run.

    - ``name`` (the key in configs, tables, output folders) and ``label`` (for figures);
      defining a subclass with a ``name`` registers it in :data:`FILTERS`;
    - ``paper``: one of the paper's four filters (the paper's experiments run those);
    - :meth:`run`: the history (a :class:`scale.history.ScaleHistory`: lambda and sigma over
      time, the poses it saw, its metric trajectory) from a prepared
      :class:`scale.estimate.ScaleRun` (its measurements, poses, IMU and settings). A filter
      of the paper's family (:class:`Estimator`) does not define it: the shared loop of
      :mod:`scale.fusion` runs its correction (``ScaleRun.run_filter`` dispatches).
    """

    name: ClassVar[str] = ""
    label: ClassVar[str] = ""
    paper: ClassVar[bool] = False

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if cls.__dict__.get("name"):
            FILTERS[cls.name] = cls

    def __init__(self, params: SVSFParams | None = None) -> None:
        self.params = params or SVSFParams()

    def run(self, problem: Any) -> Any:
        """The scale history over ``problem``'s measurements (a whole estimator's own loop)."""
        raise NotImplementedError(f"{type(self).__name__} is run by the shared loop (scale.fusion.run_fusion)")


class Estimator(ScaleEstimator, ABC):
    """The paper's filter family: a correction step (stateful only in e_post) in the shared
    multi-rate loop of :func:`scale.fusion.run_fusion`.

    The contract of a filter, all of it in its own file:

    - ``name`` and ``label``, as every :class:`ScaleEstimator`;
    - :meth:`gain_step`: the correction, in numpy (the readable definition);
    - ``kernel``: the branch of the compiled loop that computes exactly the same
      correction, or None. A filter that declares none runs in the numpy loop; a subclass
      that changes the correction of a filter with a kernel must declare its own (it
      does not inherit one: :meth:`compiled_kernel`).
    """

    kernel: ClassVar[Kernel | None] = None
    uses_posterior_error: ClassVar[bool] = True  # the SVSF family needs e_post of the previous step

    @classmethod
    def compiled_kernel(cls) -> Kernel | None:
        """The kernel this very class declares (never one inherited from a parent)."""
        kernel: Kernel | None = cls.__dict__.get("kernel")
        return kernel

    def __init__(self, params: SVSFParams | None = None) -> None:
        super().__init__(params)
        self._e_post: dict[str, np.ndarray] = {}

    def reset(self) -> None:
        self._e_post.clear()

    def previous_posterior_error(self, m: Measurement) -> np.ndarray:
        prev = self._e_post.get(m.sensor)  # none, or of another size (a step without the scale row)
        return prev if prev is not None and prev.size == m.z.size else np.zeros(m.z.size)

    @property
    def literal(self) -> bool:
        """Whether this filter reads Sect. 3.3 literally (H+ the Moore-Penrose inverse, the
        scale measured from the INS): the SVSF family with ``pseudo_inverse="moore-penrose"``."""
        return self.uses_posterior_error and self.params.pseudo_inverse == "moore-penrose"

    def kalman_shortcut(self) -> bool:
        """Whether a correction that is the EKF's in measurement space is the EKF's in the
        state too: true through the weighted H+ (``H+ H K_kf e = K_kf e``), not through the
        Moore-Penrose inverse, which leaves the unmeasured states uncorrected."""
        return not self.literal

    def to_state(self, m: Measurement, prior: Prior, delta: np.ndarray, limit: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        """The SVSF family's last step: the measurement-space correction ``delta`` mapped into
        the state by H+, and the gain that does it (:func:`gain_from_correction`, ``limit``
        where ``e_j`` vanishes). H+ is the weighted pseudo-inverse (:func:`weighted_pinv_from`),
        or under the literal reading the Moore-Penrose inverse of H (for a selection of rows,
        H^T: each measured state takes its own component)."""
        Hp = m.H.T if self.literal else weighted_pinv_from(prior)
        return Hp @ delta, gain_from_correction(Hp, delta, prior.e, limit)

    def psi(self, m: Measurement) -> np.ndarray:
        return self.params.psi_sigmas * np.sqrt(np.diag(m.R))

    def correct(self, Y: np.ndarray, P: np.ndarray, m: Measurement) -> StepResult:
        e = m.residual(Y)
        n = P.shape[0]
        rhs = np.empty((e.size, n + 1))  # [H P | e]: one factorisation gives K and S^-1 e
        HP = np.matmul(m.H, P, out=rhs[:, :n])
        rhs[:, n] = e
        HPHt = HP @ m.H.T
        S = HPHt + m.R
        sol = solve_spd(S, rhs)
        prior = Prior(e, HP, HPHt, S, sol[:, :n].T, sol[:, n])
        dY, K, layer, saturated = self.gain_step(P, m, prior)
        Y_post = Y + dY
        P_post = joseph_update(P, K, m.H, m.R)
        e_post = m.residual(Y_post) if self.uses_posterior_error else None
        if e_post is not None:
            self._e_post[m.sensor] = e_post
        return StepResult(Y_post, P_post, e, S, layer, saturated, e_post, float(e @ prior.S_inv_e))

    @abstractmethod
    def gain_step(
        self, P: np.ndarray, m: Measurement, prior: Prior
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray]:
        """Return (state correction, the gain K with K e = correction, layer, saturated)."""


def gain_from_correction(Hp: np.ndarray, delta: np.ndarray, e: np.ndarray, limit: np.ndarray) -> np.ndarray:
    """K = H+ diag(delta / e): the gain that maps ``e`` to the correction ``H+ delta``.

    Where ``e_j`` is (numerically) zero the ratio is replaced by its limit ``limit_j``
    (for the SVSF, ``A_j / psi_j``: the ratio of eq. 22 as ``e_j -> 0``, instead of 0 / 0).
    """
    small = np.abs(e) < 1e-12
    ratio = np.where(small, limit, delta / np.where(small, 1.0, e))
    return Hp * ratio[None, :]


def kalman_step(prior: Prior) -> tuple[np.ndarray, np.ndarray]:
    """The EKF's correction and gain, ``K_kf e`` and ``K_kf`` (eqs. 14/17)."""
    return prior.K_kf @ prior.e, prior.K_kf


def weighted_pinv_from(prior: Prior) -> np.ndarray:
    """H+ = P H^T (H P H^T)^-1 from the prior's H P (see :func:`scale.kalman.weighted_pinv`)."""
    return solve_spd(prior.HPHt, prior.HP).T
