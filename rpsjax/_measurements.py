"""What an instrument reads of the platform, one object per kind of reading.

A :class:`Measurement` owns everything that depends on the kind: the parameters it adds to a
calibration, the model's readings and their residual with its closed-form Jacobians, the
weights of the residual's components, the checks of the data, the frames' estimate in closed
form and the CSV columns. :data:`POSE` (a laser tracker's 6-DOF probe: the pose of {P} in {W})
and :data:`POINTS` (the positions of ``K`` targets on the platform in {W}); the calibration
modules take either by its name (``"pose"``, ``"points"``, :func:`kind`).
"""

from __future__ import annotations

import abc

import jax.numpy as jnp
import numpy as np

from . import _kinematics as kin
from . import _vec as vec
from ._frames import Frames, matrix_pose, measure, measure_points, perturb, pose_matrix

#: Readings beyond these are no instrument's: positions and legs (m), angles (rad; beyond 2 pi
#: they are most likely degrees).
PLAUSIBLE_POSITION, PLAUSIBLE_ANGLE = 1e3, 2 * np.pi


def _rot(a):
    """Rows of ``T`` (entries are arrays) and the translation, of poses ``(..., 6)``."""
    return kin.rotation_entries(a[..., 3], a[..., 4], a[..., 5]), (a[..., 0], a[..., 1], a[..., 2])


def pose_residual(pose, base, platform, measured):
    """Pose readings' residual ``(..., 6)``: the position difference (m), and the orientation error
    as a rotation vector in {W} (rad), the vee of the skew part of ``R_pred R_meas^T``: well
    defined at every orientation, also where the reported angles have a gimbal lock.
    Written per component, so that each operation is one elementwise loop over the batch.
    """
    (rb, tb), (rt, tt), (rp, tp), (rm, tm) = (_rot(x) for x in (base, pose, platform, measured))
    rot = vec.mm(vec.mm(rb, rt), rp)
    pos = vec.add(tb, vec.mv(rb, vec.add(tt, vec.mv(rt, tp))))
    e = vec.mm(rot, vec.transpose(rm))
    rv = (0.5 * (e[2][1] - e[1][2]), 0.5 * (e[0][2] - e[2][0]), 0.5 * (e[1][0] - e[0][1]))
    return jnp.stack(jnp.broadcast_arrays(*(p - m for p, m in zip(pos, tm)), *rv), -1)


def points_residual(pose, base, targets, measured):
    """Point readings' residual ``(..., K * 3)`` (m) for targets ``(..., K * 3)`` in {O'}."""
    pred = measure_points(pose, Frames(base, jnp.zeros_like(base)), targets.reshape(targets.shape[:-1] + (-1, 3)))
    return (pred - measured).reshape(pred.shape[:-2] + (-1,))


_EYE = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


def _stack_jacobian(cols, shape):
    """``(..., m, len(cols))`` from columns, each ``m`` entries (arrays or floats)."""
    rows = [jnp.stack([jnp.broadcast_to(c[i], shape) for c in cols], -1) for i in range(len(cols[0]))]
    return jnp.stack(rows, -2)


def pose_residual_jacobians(pose, base, platform, measured):
    """:func:`pose_residual`'s Jacobians with respect to ``pose``, ``base`` and ``platform``,
    ``(..., 6, 6)`` each, in closed form.

    A rotation ``w`` (rad, in {W}) of the predicted orientation moves the residual's rotation
    vector by ``G w``, ``G = (tr(E) I - E) / 2`` with ``E = R_pred R_meas^T``; an angle of a
    frame turns everything after it by its rate (:func:`rpsjax._kinematics.rotation_rates`).
    """
    (rb, _), (rt, tt), (rp, tp), (rm, _) = (_rot(x) for x in (base, pose, platform, measured))
    rbt = vec.mm(rb, rt)
    e = vec.mm(vec.mm(rbt, rp), vec.transpose(rm))
    tr = e[0][0] + e[1][1] + e[2][2]
    g = tuple(tuple(0.5 * ((tr if i == j else 0.0) - e[i][j]) for j in range(3)) for i in range(3))
    tool = vec.mv(rbt, tp)  # {O'}'s origin to {P}'s, in {W}
    arm = vec.add(vec.mv(rb, tt), tool)  # {W}'s base frame origin to {P}'s
    zero = (0.0, 0.0, 0.0)
    col = lambda dpos, w: dpos + vec.mv(g, w)  # noqa: E731
    turn = lambda w, lever: col(vec.cross(w, lever), w)  # noqa: E731
    rates = lambda a: kin.rotation_rates(a[..., 3], a[..., 4])  # noqa: E731
    j_pose = [col(c, zero) for c in vec.transpose(rb)] + [turn(vec.mv(rb, w), tool) for w in rates(pose)]
    j_base = [col(c, zero) for c in vec.transpose(_EYE)]
    j_base += [turn(w, arm) for w in rates(base)]
    j_plat = [col(c, zero) for c in vec.transpose(rbt)] + [col(zero, vec.mv(rbt, w)) for w in rates(platform)]
    shape = jnp.broadcast_shapes(*(x.shape[:-1] for x in (pose, base, platform, measured)))
    return tuple(_stack_jacobian(c, shape) for c in (j_pose, j_base, j_plat))


def points_residual_jacobians(pose, base, targets, measured):
    """:func:`points_residual`'s Jacobians with respect to ``pose`` ``(..., 3K, 6)``, ``base``
    ``(..., 3K, 6)`` and ``targets`` ``(..., 3K, 3K)``, in closed form."""
    (rb, _), (rt, tt) = _rot(base), _rot(pose)
    rbt = vec.mm(rb, rt)
    k = targets.shape[-1] // 3
    rates_b, rates_t = kin.rotation_rates(base[..., 3], base[..., 4]), kin.rotation_rates(pose[..., 3], pose[..., 4])
    shape = jnp.broadcast_shapes(pose.shape[:-1], base.shape[:-1], targets.shape[:-1], measured.shape[:-2])
    blocks = []
    for t in range(k):
        lever = vec.mv(rbt, tuple(targets[..., 3 * t + c] for c in range(3)))  # the target from {O'}, in {W}
        arm = vec.add(vec.mv(rb, tt), lever)
        j_pose = list(vec.transpose(rb)) + [vec.cross(vec.mv(rb, w), lever) for w in rates_t]
        j_base = list(vec.transpose(_EYE)) + [vec.cross(w, arm) for w in rates_b]
        j_targ = [c if s == t else (0.0, 0.0, 0.0) for s in range(k) for c in vec.transpose(rbt)]
        blocks.append([_stack_jacobian(c, shape) for c in (j_pose, j_base, j_targ)])
    return tuple(jnp.concatenate([b[i] for b in blocks], -2) for i in range(3))


def log_rotation(r):
    """Rotation vectors ``(..., 3)`` of rotations ``(..., 3, 3)`` (NumPy)."""
    c = np.clip((np.trace(r, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0)
    angle = np.arccos(c)
    w = np.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1)
    s = np.sin(angle)
    factor = np.where(s > 1e-12, angle / (2 * np.where(s > 1e-12, s, 1.0)), 0.5)
    return w * factor[..., None]


def project_rotation(m):
    """The rotations nearest to ``m (..., 3, 3)``; ``project_rotation(y.T @ x)`` minimises
    ``sum |y_i - R x_i|^2`` for centred point sets (Kabsch)."""
    u, _, vt = np.linalg.svd(m)
    flip = np.ones(m.shape[:-1])
    flip[..., 2] = np.sign(np.linalg.det(u @ vt))
    return (u * flip[..., None, :]) @ vt


def _masked_rows(rows, shape):
    """``rows`` as a float mask ``(..., N)`` for readings of batch shape ``shape (..., N)`` (None: every row)."""
    return np.ones(shape) if rows is None else np.asarray(rows, float)


class Measurement(abc.ABC):
    """A kind of reading (see the module). Instances are stateless and hashable: a compiled
    program takes one as a static argument."""

    name: str
    #: The shape of a batch of readings, as the error messages name it.
    want: str
    #: How many standard deviations ``sigma`` holds.
    sigma_count: int

    @abc.abstractmethod
    def parameter_names(self, targets: int) -> tuple:
        """The parameters this kind adds after the 22 errors and the 12 frame parameters."""

    @abc.abstractmethod
    def checked_targets(self, targets):
        """The targets as this kind takes them (None where it takes none); a ValueError if not."""

    @abc.abstractmethod
    def shape_ok(self, measured_shape, q_shape) -> bool:
        """Whether readings of ``measured_shape`` go with legs of ``q_shape (..., N, 3)``."""

    @abc.abstractmethod
    def reading_shape(self, targets: int) -> tuple:
        """The shape of one reading."""

    @abc.abstractmethod
    def positions(self, flat):
        """The position columns of flat readings ``(..., m)``."""

    @abc.abstractmethod
    def angles(self, flat):
        """The angle columns of flat readings ``(..., m)`` (None: there are none)."""

    @abc.abstractmethod
    def csv_columns(self, header) -> tuple:
        """The measurement CSV's reading columns (after q1, q2, q3)."""

    @abc.abstractmethod
    def from_columns(self, data, degrees: bool):
        """Readings from the CSV's reading columns (angles in degrees with ``degrees``)."""

    @abc.abstractmethod
    def model(self, pose, frames: Frames, targets=None):
        """What the instrument reads at platform poses ``(..., 6)`` through ``frames``."""

    @abc.abstractmethod
    def noisy(self, clean, z, noise):
        """Readings with instrument noise (``z`` standard normals of the readings' shape)."""

    @abc.abstractmethod
    def residual(self, frames: Frames, targets, measured):
        """``(fn, jac, args)``: the residual ``fn(pose, *args)``, its Jacobians and their other arguments."""

    @abc.abstractmethod
    def jacobian_columns(self, jgeom, j_base, j_other):
        """The Jacobian's column blocks in the parameters' order."""

    @abc.abstractmethod
    def row_weights(self, sigma, length: float, targets: int) -> np.ndarray:
        """1 / standard deviation of each component of one reading."""

    @abc.abstractmethod
    def groups(self, m: int) -> list:
        """The components of a flat reading of ``m`` values that share one standard deviation."""

    @abc.abstractmethod
    def rms(self, r) -> tuple:
        """The RMS of each group of components of residuals ``(n, m)``."""

    @abc.abstractmethod
    def estimate_frames(self, model_pose, measured, targets=None, rows=None) -> Frames:
        """The instrument's frames in closed form from the nominal model's poses ``(..., N, 6)``
        and the readings, using the rows ``rows (..., N)`` (bool; None: all); leaves ``(..., 6)``."""

    def __hash__(self):
        return hash(self.name)

    def __eq__(self, other):
        return isinstance(other, Measurement) and other.name == self.name

    def __repr__(self):
        return f"rpsjax._measurements.{self.name.upper()}"


class PoseReadings(Measurement):
    """The pose of the tool frame {P} in {W}, ``(..., N, 6)`` as ``(x, y, z, psi, theta, phi)`` (m, rad)."""

    name = "pose"

    def parameter_names(self, targets: int) -> tuple:
        """The parameters this kind adds after the 22 errors and the 12 frame parameters: none."""
        return ()

    def checked_targets(self, targets):
        """The targets as this kind takes them: none."""
        if targets is not None:
            raise ValueError("targets are for measurement='points'")
        return None

    #: The shape of a batch of readings, as the error messages name it.
    want = "(..., N, 6)"
    #: The standard deviations ``sigma`` holds: position (m), angle (rad).
    sigma_count = 2

    def shape_ok(self, measured_shape, q_shape) -> bool:
        """Whether readings of ``measured_shape`` go with legs of ``q_shape (..., N, 3)``."""
        return len(measured_shape) == len(q_shape) and measured_shape[:-1] == q_shape[:-1] and measured_shape[-1] == 6

    def reading_shape(self, targets: int) -> tuple:
        """The shape of one reading: ``(6,)``."""
        return (6,)

    def positions(self, flat):
        """The position columns of readings ``(..., m)``."""
        return flat[..., :3]

    def angles(self, flat):
        """The angle columns of readings ``(..., m)`` (None: there are none)."""
        return flat[..., 3:]

    def csv_columns(self, header) -> tuple:
        """The measurement CSV's reading columns (after q1, q2, q3)."""
        return ("x", "y", "z", "psi", "theta", "phi")

    def from_columns(self, data, degrees: bool):
        """Readings ``(N, 6)`` from the CSV's reading columns ``(N, 6)`` (angles in degrees with ``degrees``)."""
        return np.concatenate([data[:, :3], np.deg2rad(data[:, 3:]) if degrees else data[:, 3:]], -1)

    def model(self, pose, frames: Frames, targets=None):
        """The readings of poses ``(..., 6)`` through ``frames``: ``(..., 6)``."""
        return measure(pose, frames)

    def noisy(self, clean, z, noise):
        """Readings with instrument noise: ``z (..., 6)`` standard normals, ``noise = (position m,
        angle rad)``: the position moves by ``noise[0] z[:3]``, the orientation by the rotation
        ``noise[1] z[3:]`` in {W} (:func:`rpsjax._frames.perturb`)."""
        return perturb(clean, z, noise)

    def residual(self, frames: Frames, targets, measured):
        """``(fn, jac, args)``: the residual ``fn(pose, *args)``, its Jacobians and their other arguments."""
        return pose_residual, pose_residual_jacobians, (frames.base, frames.platform, measured)

    def jacobian_columns(self, jgeom, j_base, j_other):
        """The Jacobian's column blocks in the parameters' order (errors, base, platform)."""
        return [jgeom, j_base, j_other]

    def row_weights(self, sigma, length: float, targets: int) -> np.ndarray:
        """``(6,)`` 1 / standard deviation of each component: ``sigma = (position m, angle rad)``;
        without it 1 per metre and ``length`` per radian (angles as arcs of that radius)."""
        pos, ang = (1.0, 1.0 / length) if sigma is None else np.broadcast_to(np.asarray(sigma, float), (2,))
        return np.array([1 / pos] * 3 + [1 / ang] * 3)

    def groups(self, m: int) -> list:
        """The components that share one standard deviation: positions, angles."""
        return [slice(0, 3), slice(3, 6)]

    def rms(self, r) -> tuple:
        """The RMS of the position and of the angle components of residuals ``(n, 6)``."""
        return float(np.sqrt(np.mean(r[:, :3] ** 2))), float(np.sqrt(np.mean(r[:, 3:] ** 2)))

    def estimate_frames(self, model_pose, measured, targets=None, rows=None) -> Frames:
        """Closed-form frames (``M_n = B T_n P``, the AX = YB problem): the relative motions
        ``M_n M_0^-1 = B (T_n T_0^-1) B^-1`` (``0``: the first row used) give ``R_B`` by a
        rotation fit of their rotation vectors; ``R_P`` is the rotation mean of
        ``R_Tn^T R_B^T R_Mn``; both translations follow by linear least squares. Every
        calibration of the batch at once."""
        rt, tt = pose_matrix(np.asarray(model_pose, float))
        rm, tm = pose_matrix(np.asarray(measured, float))
        w = _masked_rows(rows, rt.shape[:-2])[..., None]  # (..., N, 1)
        first = lambda x: np.take_along_axis(x, np.argmax(w[..., 0] > 0, -1)[..., None, None, None], -3)  # noqa: E731
        alpha = log_rotation(rm @ np.swapaxes(first(rm), -1, -2)) * w  # (the first row's are zero)
        beta = log_rotation(rt @ np.swapaxes(first(rt), -1, -2))
        moved = np.sum(w[..., 0], -1) > 1
        rb = np.where(moved[..., None, None], project_rotation(np.swapaxes(alpha, -1, -2) @ beta), np.eye(3))
        rp = project_rotation(
            np.sum((np.swapaxes(rt, -1, -2) @ np.swapaxes(rb, -1, -2)[..., None, :, :] @ rm) * w[..., None], -3)
        )
        # t_Mn - R_B t_Tn = [R_B R_Tn, I] [t_P; t_B], over the rows used
        rbt = rb[..., None, :, :] @ rt
        a = np.concatenate([rbt, np.broadcast_to(np.eye(3), rt.shape)], -1) * w[..., None]
        b = (tm - np.einsum("...ij,...nj->...ni", rb, tt)) * w
        lead = a.shape[:-3]
        sol = (np.linalg.pinv(a.reshape(lead + (-1, 6))) @ b.reshape(lead + (-1, 1)))[..., 0]
        return Frames(matrix_pose(rb, sol[..., 3:]), matrix_pose(rp, sol[..., :3]))


class PointReadings(Measurement):
    """The positions in {W} of ``K`` targets fixed on the platform, ``(..., N, K, 3)`` (m); the
    targets' positions in {O'} are calibration parameters (their start given)."""

    name = "points"
    want = "(..., N, K, 3)"

    def parameter_names(self, targets: int) -> tuple:
        """The targets' coordinates in {O'}: ``target1_x .. targetK_z``."""
        return tuple(f"target{k + 1}_{c}" for k in range(targets) for c in "xyz")

    def checked_targets(self, targets):
        """The targets' start ``(K, 3)`` (m), checked."""
        if targets is None:
            raise ValueError("point measurements need targets: their (K, 3) positions in {O'} (m), a starting guess")
        t = np.asarray(targets, float)
        if t.ndim != 2 or t.shape[1] != 3 or len(t) < 1 or not np.all(np.isfinite(t)):
            raise ValueError(f"targets must be a finite (K, 3) array (m), got shape {t.shape}")
        return t

    sigma_count = 1

    def shape_ok(self, measured_shape, q_shape) -> bool:
        return (
            len(measured_shape) == len(q_shape) + 1
            and measured_shape[: len(q_shape) - 1] == q_shape[:-1]
            and measured_shape[-1] == 3
        )

    def reading_shape(self, targets: int) -> tuple:
        """``(K, 3)``."""
        return (targets, 3)

    def positions(self, flat):
        return flat

    def angles(self, flat):
        return None

    def csv_columns(self, header) -> tuple:
        """``t1_x, t1_y, t1_z, t2_x, ...`` as many targets as the header has; a ValueError without any."""
        k = 0
        while f"t{k + 1}_x" in header:
            k += 1
        if k == 0:
            raise ValueError(f"point measurements need columns t1_x,t1_y,t1_z (and t2_x, ...); header is {','.join(header)}")
        return tuple(f"t{j + 1}_{c}" for j in range(k) for c in "xyz")

    def from_columns(self, data, degrees: bool):
        """Readings ``(N, K, 3)`` from the CSV's reading columns ``(N, 3 K)``."""
        return data.reshape(len(data), -1, 3)

    def model(self, pose, frames: Frames, targets=None):
        """The targets' positions in {W} seen through ``frames.base`` (the platform frame plays no
        part): ``(..., K, 3)``."""
        return measure_points(pose, frames, targets)

    def noisy(self, clean, z, noise):
        """Readings ``(..., K, 3)`` with noise ``noise[0] z`` (m): ``z`` standard normals of the
        readings' shape, or ``(..., 6)`` per reading, whose first three move every target alike."""
        return clean + noise[0] * (z if z.shape == clean.shape else z[..., None, :3])

    def residual(self, frames: Frames, targets, measured):
        return points_residual, points_residual_jacobians, (frames.base, targets.reshape(targets.shape[:-2] + (-1,)), measured)

    def jacobian_columns(self, jgeom, j_base, j_other):
        """Errors, base, the platform frame's (zero: points do not see {P}), the targets."""
        return [jgeom, j_base, jnp.zeros(j_base.shape, j_base.dtype), j_other]

    def row_weights(self, sigma, length: float, targets: int) -> np.ndarray:
        """``(3 K,)`` 1 / ``sigma`` (m; 1 without it)."""
        s = 1.0 if sigma is None else float(np.asarray(sigma).reshape(-1)[0])
        return np.full(3 * targets, 1.0 / s)

    def groups(self, m: int) -> list:
        return [slice(0, m)]

    def rms(self, r) -> tuple:
        return float(np.sqrt(np.mean(r**2))), float("nan")

    def estimate_frames(self, model_pose, measured, targets=None, rows=None) -> Frames:
        """One rigid fit of every target reading of the rows used (Kabsch), every calibration of
        the batch at once; ``platform`` the identity."""
        rt, tt = pose_matrix(np.asarray(model_pose, float))
        x = tt[..., None, :] + np.einsum("...nij,kj->...nki", rt, np.asarray(targets))  # (..., N, K, 3)
        y = np.asarray(measured, float)
        w = np.broadcast_to(_masked_rows(rows, rt.shape[:-2])[..., None, None], x.shape[:-1] + (1,))
        flat = lambda v: v.reshape(v.shape[:-3] + (-1, v.shape[-1]))  # noqa: E731  (..., N K, .)
        x, y, w = flat(x), flat(y), flat(w)
        mean = lambda v: np.sum(v * w, -2) / np.maximum(np.sum(w, -2), 1.0)  # noqa: E731  (no rows: 0)
        xm, ym = mean(x), mean(y)
        rb = project_rotation(np.swapaxes((y - ym[..., None, :]) * w, -1, -2) @ (x - xm[..., None, :]))
        return Frames(matrix_pose(rb, ym - np.einsum("...ij,...j->...i", rb, xm)), np.zeros(rb.shape[:-2] + (6,)))


POSE, POINTS = PoseReadings(), PointReadings()
#: The kinds by name.
MEASUREMENTS = {m.name: m for m in (POSE, POINTS)}


def kind(measurement) -> Measurement:
    """The :class:`Measurement` named ``measurement`` (or given); a one-line ValueError otherwise."""
    if isinstance(measurement, Measurement):
        return measurement
    if measurement not in MEASUREMENTS:
        raise ValueError(f"measurement must be one of {tuple(MEASUREMENTS)}, got {measurement!r}")
    return MEASUREMENTS[measurement]
