"""The paper's residual networks (eq. 12–14): a position branch and an orientation branch.

The hybrid model predicts the pose of the target in the **robot base frame** as

    P = P_t + ΔP,    R = ΔR · R_t                                        (eq. 14)

where ``{P_t, R_t}`` is the skeleton pose (DH model, computed by the caller) and ``ΔP`` (mm),
``ΔR`` come from the networks below, fed with the 90-feature joint encoding of
:mod:`armcal.encoding`.

* :class:`PositionBranch` — MLP 90 → 256 → 128 → 64 → 3, ReLU, linear output (eq. 12). Its
  output is in *standardised* units; :class:`ResidualNetworks` maps it to mm with the
  per-axis mean and std of the training ``ΔP`` targets.
* :class:`OrientationBranch` — MLP 90 → 512 → 256 → 128 → 64 → 9, reshaped to a 3×3 matrix
  ``M = R0 + S ⊙ out`` and projected onto SO(3) by the differentiable SVD layer
  :func:`armcal.rotations.special_procrustes` (eq. 13, ``det ΔR = +1``). ``R0`` is the chordal
  mean of the training ``ΔR`` targets and ``S`` their element-wise spread, so an untrained
  branch (whose last layer starts small) predicts nearly the mean correction.
* :class:`ResidualNetworks` — both branches plus the input scaler (per-feature mean/std of the
  encoding on the training set) and the ``ΔP`` output scaler. The MLPs run in float32; the
  scalers, ``M`` and the SVD run in float64, and results are returned as float64.

Weights travel as plain arrays (:meth:`ResidualNetworks.to_arrays`,
:meth:`ResidualNetworks.from_arrays`) with a JSON-safe :meth:`ResidualNetworks.config`, so a
model store can save an ``.npz`` without pickle.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from armcal.learning.encoding import encoded_size
from armcal.errors import DataError, ModelFileError
from armcal.geometry.rotations import special_procrustes

__all__ = [
    "POSITION_HIDDEN",
    "ORIENTATION_HIDDEN",
    "PositionBranch",
    "OrientationBranch",
    "ResidualNetworks",
    "chordal_mean",
]

POSITION_HIDDEN = (256, 128, 64)
ORIENTATION_HIDDEN = (512, 256, 128, 64)
_LAST_LAYER_INIT_SCALE = 0.1
_CONFIG_KEYS = ("n_joints", "hidden_pos", "hidden_rot", "dropout_pos", "dropout_rot", "orientation")


def _mlp(n_in: int, hidden, n_out: int, dropout: float) -> nn.Sequential:
    """ReLU MLP with a linear output layer whose initial weights are shrunk (starts near 0)."""
    layers: list[nn.Module] = []
    width = n_in
    for h in hidden:
        layers.append(nn.Linear(width, int(h)))
        layers.append(nn.ReLU())
        if dropout > 0:
            layers.append(nn.Dropout(dropout))
        width = int(h)
    last = nn.Linear(width, n_out)
    with torch.no_grad():
        last.weight.mul_(_LAST_LAYER_INIT_SCALE)
        last.bias.zero_()
    layers.append(last)
    return nn.Sequential(*layers)


def chordal_mean(R) -> torch.Tensor:
    """Chordal L2 mean rotation of ``R`` (N, 3, 3): the rotation closest to their average."""
    R = torch.as_tensor(R)
    return special_procrustes(R.mean(dim=0))


class PositionBranch(nn.Module):
    """``f_pos`` of eq. 12: MLP ``n_features → hidden… → 3`` (ReLU, linear output, optional dropout).

    Input: (N, n_features) standardised encoding; output: (N, 3) standardised ``ΔP``.
    """

    def __init__(self, n_features: int = 90, hidden=POSITION_HIDDEN, dropout: float = 0.0):
        super().__init__()
        self.net = _mlp(n_features, hidden, 3, dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class OrientationBranch(nn.Module):
    """``f_rot`` of eq. 13: MLP ``n_features → hidden… → 9`` then the SVD layer onto SO(3).

    ``M = R0 + S ⊙ out.view(3, 3)`` in float64, ``ΔR = special_procrustes(M)`` (``det = +1``).
    Buffers: ``R0`` (3, 3) reference rotation (chordal mean of the training targets, identity
    until set) and ``S`` (3, 3) element-wise spread of the targets (ones until set).

    Input: (N, n_features) standardised encoding; output: (N, 3, 3) float64 rotations.
    """

    def __init__(self, n_features: int = 90, hidden=ORIENTATION_HIDDEN, dropout: float = 0.0):
        super().__init__()
        self.net = _mlp(n_features, hidden, 9, dropout)
        self.register_buffer("R0", torch.eye(3, dtype=torch.float64))
        self.register_buffer("S", torch.ones(3, 3, dtype=torch.float64))

    def set_reference(self, R0, S) -> None:
        """Set the reference rotation ``R0`` (3, 3) and the output spread ``S`` (3, 3) or scalar."""
        with torch.no_grad():
            self.R0.copy_(torch.as_tensor(R0, dtype=torch.float64))
            self.S.copy_(torch.as_tensor(S, dtype=torch.float64).expand(3, 3))

    def matrix(self, x: torch.Tensor) -> torch.Tensor:
        """(N, 3, 3) float64 unconstrained matrix ``M = R0 + S ⊙ out`` before the SVD layer."""
        out = self.net(x).to(torch.float64).reshape(list(x.shape[:-1]) + [3, 3])
        return self.R0 + self.S * out

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return special_procrustes(self.matrix(x))


class ResidualNetworks(nn.Module):
    """Both residual branches with their scalers: joint angles → ``(ΔP mm, ΔR)``.

    Args:
        n_joints: joints per pose (6 → 90 encoded features).
        hidden_pos, hidden_rot: hidden widths of the two MLPs (paper: 256-128-64, 512-256-128-64).
        dropout_pos, dropout_rot: dropout rates after each hidden ReLU.
        orientation: False for a position-only model (no orientation branch; ``ΔR = I``).

    Buffers (float64): ``x_mean``, ``x_std`` (n_features,) input scaler; ``p_mean``, ``p_std``
    (3,) the ``ΔP`` scaler in mm. They are identity transforms until
    :meth:`set_scalers` (training does this on the training set).
    """

    def __init__(
        self,
        n_joints: int = 6,
        hidden_pos=POSITION_HIDDEN,
        hidden_rot=ORIENTATION_HIDDEN,
        dropout_pos: float = 0.0,
        dropout_rot: float = 0.0,
        orientation: bool = True,
    ):
        super().__init__()
        self.n_joints = int(n_joints)
        self.hidden_pos = tuple(int(h) for h in hidden_pos)
        self.hidden_rot = tuple(int(h) for h in hidden_rot)
        self.dropout_pos = float(dropout_pos)
        self.dropout_rot = float(dropout_rot)
        n_features = encoded_size(self.n_joints)
        self.register_buffer("x_mean", torch.zeros(n_features, dtype=torch.float64))
        self.register_buffer("x_std", torch.ones(n_features, dtype=torch.float64))
        self.register_buffer("p_mean", torch.zeros(3, dtype=torch.float64))
        self.register_buffer("p_std", torch.ones(3, dtype=torch.float64))
        iu = torch.triu_indices(2 * self.n_joints, 2 * self.n_joints)  # the encoding's pair indices, once (not saved)
        self.register_buffer("_pair_i", iu[0].clone(), persistent=False)
        self.register_buffer("_pair_j", iu[1].clone(), persistent=False)
        self.position = PositionBranch(n_features, self.hidden_pos, self.dropout_pos)
        self.orientation = OrientationBranch(n_features, self.hidden_rot, self.dropout_rot) if orientation else None

    @property
    def has_orientation(self) -> bool:
        return self.orientation is not None

    @property
    def n_features(self) -> int:
        return self.x_mean.shape[0]

    def _net_dtype(self) -> torch.dtype:
        return next(self.position.parameters()).dtype

    def set_scalers(self, x_mean, x_std, p_mean, p_std) -> None:
        """Set the input scaler (per-feature mean/std) and the ``ΔP`` scaler (per-axis mean/std, mm)."""
        with torch.no_grad():
            for buf, val in ((self.x_mean, x_mean), (self.x_std, x_std), (self.p_mean, p_mean), (self.p_std, p_std)):
                buf.copy_(torch.as_tensor(val, dtype=torch.float64))

    def features(self, q) -> torch.Tensor:
        """(N, n_features) standardised encoding of joint angles ``q`` (N, n_joints) rad, in the net dtype."""
        q = q if isinstance(q, torch.Tensor) else torch.as_tensor(np.asarray(q, dtype=np.float64))
        if q.ndim != 2 or q.shape[-1] != self.n_joints:
            raise DataError(f"joint angles: expected shape (N, {self.n_joints}) in rad, found {tuple(q.shape)}")
        return self.standardise(q.to(torch.float64)).to(self._net_dtype())

    def standardise(self, q: torch.Tensor) -> torch.Tensor:
        """(N, n_features) float64 standardised encoding of float64 joint angles q (N, n_joints) rad,
        unchecked (TorchScript-able; :meth:`features` is the checked entry point)."""
        sc = torch.stack([torch.sin(q), torch.cos(q)], dim=-1).flatten(-2)  # encode_joints, with its indices precomputed
        enc = torch.cat([sc, sc.index_select(-1, self._pair_i) * sc.index_select(-1, self._pair_j)], dim=-1)
        return (enc - self.x_mean) / self.x_std

    def position_from_features(self, x: torch.Tensor) -> torch.Tensor:
        """(N, 3) float64 ``ΔP`` in mm from standardised features."""
        return self.p_mean + self.p_std * self.position(x).to(torch.float64)

    def orientation_from_features(self, x: torch.Tensor) -> torch.Tensor:
        """(N, 3, 3) float64 ``ΔR`` from standardised features (identity for position-only models)."""
        if self.orientation is None:
            return torch.eye(3, dtype=torch.float64, device=x.device).expand(x.shape[0], 3, 3)
        return self.orientation(x)

    @torch.jit.unused  # the checked Python entry point; compiled callers use standardise + *_from_features
    def forward(self, q) -> tuple[torch.Tensor, torch.Tensor]:
        """Residuals for joint angles ``q`` (N, n_joints) in rad.

        Returns:
            ``(ΔP (N, 3) mm, ΔR (N, 3, 3))``, both float64, differentiable.
        """
        x = self.features(q)
        return self.position_from_features(x), self.orientation_from_features(x)

    def predict(self, q) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`forward` in eval mode without gradients, as float64 numpy arrays."""
        was_training = self.training
        self.eval()
        try:
            with torch.no_grad():
                dP, dR = self(q)
        finally:
            self.train(was_training)
        return dP.cpu().numpy(), dR.cpu().numpy()

    # --- serialisation -------------------------------------------------------------------

    def config(self) -> dict:
        """JSON-safe constructor arguments: ``ResidualNetworks(**net.config())`` rebuilds the shape."""
        return {
            "n_joints": self.n_joints,
            "hidden_pos": list(self.hidden_pos),
            "hidden_rot": list(self.hidden_rot),
            "dropout_pos": self.dropout_pos,
            "dropout_rot": self.dropout_rot,
            "orientation": self.has_orientation,
        }

    def to_arrays(self) -> dict[str, np.ndarray]:
        """All weights and buffers as numpy arrays keyed by their ``state_dict`` names (for ``np.savez``)."""
        return {k: v.detach().cpu().numpy().copy() for k, v in self.state_dict().items()}

    @classmethod
    def from_arrays(cls, arrays, config: dict) -> "ResidualNetworks":
        """Rebuild a module from :meth:`to_arrays` output and :meth:`config`; raises ``ModelFileError``.

        Args:
            arrays: mapping name → array (a dict, or an ``np.load`` result of an ``.npz``).
            config: the dict :meth:`config` returned.
        Returns:
            The module in eval mode, with identical outputs to the one saved.
        """
        if not isinstance(config, dict):
            raise ModelFileError(f"network config: expected a dict with keys {', '.join(_CONFIG_KEYS)}, found {type(config).__name__}")
        unknown = sorted(set(config) - set(_CONFIG_KEYS))
        if unknown:
            raise ModelFileError(f"network config: unknown key(s) {', '.join(unknown)}; expected {', '.join(_CONFIG_KEYS)} (written by a newer armcal?)")
        try:
            net = cls(**config)
        except (TypeError, ValueError) as exc:
            raise ModelFileError(f"network config: cannot build the networks from {config!r} ({exc})") from None
        expected = net.state_dict()
        names = set(arrays.keys())
        missing = sorted(set(expected) - names)
        extra = sorted(names - set(expected))
        if missing or extra:
            raise ModelFileError(
                f"network weights do not match the config: missing {missing or 'none'}, unexpected {extra or 'none'}; "
                "the weights file and model config come from different models"
            )
        state = {}
        for name, ref in expected.items():
            arr = np.asarray(arrays[name])
            if tuple(arr.shape) != tuple(ref.shape):
                raise ModelFileError(f"network weight {name}: expected shape {tuple(ref.shape)}, found {arr.shape}; the weights file is damaged or from another model")
            if not np.all(np.isfinite(arr)):
                raise ModelFileError(f"network weight {name}: contains NaN or inf; the weights file is damaged")
            state[name] = torch.as_tensor(arr.copy(), dtype=ref.dtype)
        net.load_state_dict(state)
        return net.eval()

