"""The stages of :meth:`armcal.calibrator.Calibrator.fit`, each returning a typed result.

In the order a fit runs them:

1. :class:`~armcal.fitting.spec.FitSpec` (``spec``): the settings checked, the robot loaded, the
   training and GP settings resolved and the one validation split drawn — frozen, read by every
   stage; :func:`~armcal.fitting.skeleton.check_poses`: enough poses for the method's unknowns.
2. The model stage of the method, returning a :class:`~armcal.fitting.state.ModelFit`:
   :func:`~armcal.fitting.gp.fit_gp_method` (``gp``: skeleton + GP, with its uncertainty),
   :func:`~armcal.fitting.networks.fit_without_networks` (too few validation poses),
   :func:`~armcal.fitting.skeleton.fit_skeleton` (``nominal``, ``frames``, ``lm``) or
   :func:`~armcal.fitting.networks.fit_networks` (``hybrid``, ``coupled``, ``dnn``). The LM
   skeleton's joint errors are chosen by one :class:`~armcal.fitting.joint_errors.JointErrorSelector`
   per fit, which returns its choice and keeps the K-fold skeletons it identified.
3. :func:`~armcal.fitting.stack.fit_stack` (the residual stack) or
   :func:`~armcal.fitting.uncertainty.fit_uncertainty` (the uncertainty GP), returning an
   :class:`~armcal.fitting.state.UncertaintyFit`.
4. :class:`~armcal.fitting.state.FittedState`: the fitted attributes, assembled from those
   results and set on the calibrator; :mod:`~armcal.fitting.store` writes and reads it.

The models predict through :class:`~armcal.fitting.forward.Predictor` (:mod:`~armcal.fitting.forward`).
"""

from armcal.fitting.forward import GPForward, Predictor, StackForward, build_forward
from armcal.fitting.gp import fit_gp_method
from armcal.fitting.joint_errors import JointErrorSelector, Selection
from armcal.fitting.networks import fit_networks, fit_without_networks
from armcal.fitting.provenance import make_provenance, pose_fingerprints
from armcal.fitting.skeleton import Skeleton, check_poses, fit_skeleton
from armcal.fitting.spec import FitSpec, identification_options
from armcal.fitting.stack import fit_stack
from armcal.fitting.state import FittedState, ModelFit, UncertaintyFit
from armcal.fitting.store import read_state, write_state
from armcal.fitting.uncertainty import fit_uncertainty

__all__ = [
    "FitSpec", "FittedState", "GPForward", "JointErrorSelector", "ModelFit", "Predictor", "Selection", "Skeleton", "StackForward", "UncertaintyFit",
    "build_forward", "check_poses", "fit_gp_method", "fit_networks", "fit_skeleton", "fit_stack", "fit_uncertainty", "fit_without_networks",
    "identification_options", "make_provenance", "pose_fingerprints", "read_state", "write_state",
]
