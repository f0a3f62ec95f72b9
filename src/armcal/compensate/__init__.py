"""Compensated joint commands: the joints that make the *real* arm reach a desired pose.

A calibrated model (:class:`armcal.calibrator.Calibrator`) predicts where the measured target
really is for joints q. Compensation inverts it: for each desired pose it finds q with
``model(q) = desired``, batched over all rows, in float64.

* :func:`compensate_poses` — desired poses of the measured target in the **tracker frame** (the
  frame of the calibration data; :class:`armcal.data.Targets`), mapped into the robot base frame
  with the session's base ``T_meas_base`` (:meth:`GeometricModel.to_base`). Position-only rows (no
  orientation) fix the position and take the smallest joint change from the start (minimum-norm
  steps).
* :func:`compensate_program` — a joint program written for the controller's *nominal* model.
  Its intent is ``T_int(q) = FK_nominal(q) · T_flange_target``, the nominal DH chain in the
  model's base frame (frame 0 of the identified chain) with the model's identified tool of the
  target: the frames are the ones the model itself uses, so the only difference between intent
  and prediction is the kinematic and non-geometric error the calibration found. The solve starts
  from the program's own joints.
* :func:`nominal_ik` — numerical inverse kinematics of a geometric (DH) model: the robot file's
  nominal one, or a calibrated model's skeleton.
* The start where a target has no joints is the skeleton's geometric IK in the requested
  configuration nearest to home: in closed form where the skeleton fits a spherical-wrist or UR
  structure (:mod:`armcal.geometry.analytic_ik`, all eight solutions, polished on the skeleton by
  a few damped least-squares steps), else — and next to the workspace edge or a singularity,
  where the closed form of the nearest ideal structure is unsure — numerically from seeds.
  Where the skeleton does not reach a pose the model does (next to a singularity its workspace
  ends within the model's corrections of the model's), the skeleton's nearest approach starts
  the solve; where the configuration is left free and the model cannot serve the pose in the
  nearest one, the others are tried; a solve that stalls next to a singularity goes on from
  where it stopped, for ten times the iterations, before it is refused (docs/configurations.md).

An arm with joints to spare for the task (seven for a pose, four or more for a position; six-axis
arms keep their path) takes the solution nearest to its start joints, else to home, inside the
limits (:mod:`~armcal.compensate.posture`; ``info["posture"]`` names the rule); ``hold_joints``
keeps named joints where the start put them.

Solver settings are a :class:`CompensationSettings`; the solver itself — damped least squares /
Levenberg–Marquardt on ``e = [P* − P(q) (mm); w · Log(R*·R(q)ᵀ) (rad)]`` (``w`` =
``orientation_weight`` mm/rad), batched, per-row adaptive damping — is
:func:`armcal.geometry.ik.solve_poses`, on the Jacobian ``jacobian=`` names
(:mod:`armcal.compensate.model_solve`).

The package, one module a job (docs/architecture.md lists the stages in order):

* :mod:`~armcal.compensate.settings` — the settings and the statuses;
* :mod:`~armcal.compensate.result` — the result and its output file;
* :mod:`~armcal.compensate.arm` — reach, joint limits, singularities and configuration signs;
* :mod:`~armcal.compensate.skeleton_ik` — numerical IK of a DH model (:func:`nominal_ik`);
* :mod:`~armcal.compensate.jobs`, :mod:`~armcal.compensate.configured_ik` — the skeleton's IK
  in a requested configuration, nearest to home (closed form, seed table, clamped re-solve);
* :mod:`~armcal.compensate.posture` — the posture of arms with joints to spare, held joints;
* :mod:`~armcal.compensate.request` — the frozen request of a call and its mutable progress;
* :mod:`~armcal.compensate.model_solve` — the calibrated model's own solve;
* :mod:`~armcal.compensate.rules` — the refusal rules;
* :mod:`~armcal.compensate.stages` — the stages of the pipeline;
* :mod:`~armcal.compensate.api` — the public calls and the pipeline.

Statuses (:class:`Status`, values :data:`STATUSES`), checked in this order; every refused row says
why in ``reason``:

* ``unreachable`` — the desired position is farther from the base than the arm's reach bound
  (sum of the link lengths ``√(a² + d²)`` plus the tool offset); or, with no start joints, the
  geometric IK found no solution in the requested configuration (the closed form has none, or
  none from any seed) and its nearest approach, where it came within ``unreachable_mm``, did not
  lead the model's solve there either; or the solve stalled at more than
  ``unreachable_mm`` / ``unreachable_deg`` from the target.
* ``not_converged`` — closer than that, but not within ``tol_mm`` / ``tol_deg`` after
  ``max_iterations``.
* ``branch_change`` — the solution left the start configuration: a joint moved more than
  ``max_joint_change_deg`` (default 20°) from its start, or the sign of ``det J`` of the skeleton's
  geometric Jacobian changed between start and solution. ``det J`` is the product of the
  shoulder, elbow and wrist singular factors, so its sign flips exactly when a singularity lies
  between the two — the configuration flags (lefty/righty, elbow up/down, wrist flip) a
  controller refuses to change in a Cartesian move.
* ``joint_limits`` — a joint of the solution lies outside the robot's limits (no 2π wrapping: the
  solution stays continuous with the start).
* ``uncertain`` — with ``max_r95_mm`` set, the model's 95 % position uncertainty radius at the
  solution (``Calibrator.pose_uncertainty``) is above it.
* ``ok`` — within tolerance.

Units: mm, rad inside; residuals reported in mm and degrees. Quaternions, where they cross an
interface (files), are w, x, y, z.
"""

from __future__ import annotations

from armcal.compensate.api import FRAMES, compensate_poses, compensate_program, intended_poses, work_object_matrix
from armcal.compensate.arm import configuration_sign, reach_bound
from armcal.compensate.result import CompensationResult, write_compensation
from armcal.compensate.settings import JACOBIANS, STATUSES, CompensationSettings, Status
from armcal.compensate.skeleton_ik import IKResult, nominal_ik

__all__ = [
    "Status",
    "STATUSES",
    "JACOBIANS",
    "CompensationSettings",
    "CompensationResult",
    "IKResult",
    "FRAMES",
    "compensate_poses",
    "work_object_matrix",
    "compensate_program",
    "nominal_ik",
    "intended_poses",
    "write_compensation",
    "reach_bound",
    "configuration_sign",
]
