"""Joint encoding (eq. 10–11) and the residual networks (eq. 12–14)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from armcal.learning.encoding import encode_joints, encode_joints_naive, encoded_size
from armcal.errors import ArmcalError, DataError, ModelFileError
from armcal.learning.networks import OrientationBranch, PositionBranch, ResidualNetworks, chordal_mean

# --- encoding ---------------------------------------------------------------------------------


def _pair_index(i: int, j: int, m: int = 12) -> int:
    """Position of q_sc[i]·q_sc[j] (i ≤ j) in the row-major upper triangle."""
    return i * m - i * (i - 1) // 2 + (j - i)


def test_encoded_size():
    assert encoded_size(6) == 90
    assert encoded_size(1) == 2 + 3


def test_encoding_hand_worked_values():
    q = torch.tensor([math.pi / 2, 0.0, math.pi / 6, -math.pi / 2, math.pi, math.pi / 3], dtype=torch.float64)
    enc = encode_joints(q)
    assert enc.shape == (90,)
    r3 = math.sqrt(3) / 2
    sc = [1.0, 0.0, 0.0, 1.0, 0.5, r3, -1.0, 0.0, 0.0, -1.0, r3, 0.5]
    np.testing.assert_allclose(enc[:12].numpy(), sc, atol=1e-15)
    comb = enc[12:]
    assert comb[0] == pytest.approx(1.0)  # sin²θ1
    assert comb[1] == pytest.approx(0.0, abs=1e-15)  # sinθ1·cosθ1
    assert comb[11] == pytest.approx(0.5)  # sinθ1·cosθ6
    assert comb[12] == pytest.approx(0.0, abs=1e-15)  # cos²θ1 (row 1 starts at 12)
    assert comb[_pair_index(4, 5)] == pytest.approx(0.5 * r3)  # sinθ3·cosθ3
    assert comb[_pair_index(4, 10)] == pytest.approx(0.5 * r3)  # sinθ3·sinθ6
    assert comb[_pair_index(6, 9)] == pytest.approx(1.0)  # sinθ4·cosθ5 = (−1)(−1)
    assert comb[77] == pytest.approx(0.25)  # cos²θ6, the last entry
    assert _pair_index(11, 11) == 77


@pytest.mark.parametrize("shape", [(), (1,), (7,), (2, 3)])
def test_encoding_matches_naive_twin_for_any_batch_shape(shape):
    rng = np.random.default_rng(1)
    q = rng.uniform(-math.pi, math.pi, size=shape + (6,))
    enc = encode_joints(torch.as_tensor(q))
    assert enc.shape == shape + (90,)
    ref = encode_joints_naive(q.reshape(-1, 6)).reshape(shape + (90,))
    np.testing.assert_allclose(enc.numpy(), ref, rtol=0, atol=1e-15)


def test_encoding_keeps_dtype_and_accepts_arrays():
    q32 = torch.zeros(3, 6, dtype=torch.float32)
    assert encode_joints(q32).dtype == torch.float32
    out = encode_joints(np.zeros((2, 6)))
    assert out.dtype == torch.float64
    assert out[0, 1] == 1.0  # cos 0


def test_encoding_rejects_scalar():
    with pytest.raises(DataError, match="expected shape"):
        encode_joints(torch.tensor(1.0))


# --- branches ---------------------------------------------------------------------------------


def test_branch_shapes_match_the_paper():
    pos = PositionBranch()
    widths = [(m.in_features, m.out_features) for m in pos.net if isinstance(m, torch.nn.Linear)]
    assert widths == [(90, 256), (256, 128), (128, 64), (64, 3)]
    rot = OrientationBranch()
    widths = [(m.in_features, m.out_features) for m in rot.net if isinstance(m, torch.nn.Linear)]
    assert widths == [(90, 512), (512, 256), (256, 128), (128, 64), (64, 9)]
    assert sum(isinstance(m, torch.nn.ReLU) for m in rot.net) == 4
    assert isinstance(rot.net[-1], torch.nn.Linear)  # linear output


def test_dropout_is_optional():
    assert not any(isinstance(m, torch.nn.Dropout) for m in PositionBranch().net)
    assert sum(isinstance(m, torch.nn.Dropout) for m in PositionBranch(dropout=0.2).net) == 3


def test_orientation_gradcheck_through_svd_layer_near_identity():
    """The SVD path near repeated singular values (M ≈ I), float64, small net."""
    torch.manual_seed(0)
    branch = OrientationBranch(n_features=4, hidden=(6, 5), dropout=0.0).double()
    branch.set_reference(torch.eye(3), 1e-2)
    x = torch.randn(3, 4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(branch, (x,), eps=1e-6, atol=1e-6)


def test_orientation_gradcheck_far_from_identity():
    torch.manual_seed(1)
    branch = OrientationBranch(n_features=4, hidden=(6,)).double()
    branch.set_reference(torch.as_tensor(Rotation.from_rotvec([0.3, -1.0, 2.0]).as_matrix()), 0.7)
    x = torch.randn(4, 4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(branch, (x,), eps=1e-6, atol=1e-6)


def test_orientation_output_is_a_proper_rotation_even_from_a_reflection():
    torch.manual_seed(2)
    branch = OrientationBranch(n_features=5, hidden=(8,))
    branch.set_reference(-torch.eye(3), 0.5)  # M has det < 0: the SVD layer must flip it
    with torch.no_grad():
        R = branch(torch.randn(50, 5))
    assert R.dtype == torch.float64
    np.testing.assert_allclose(torch.linalg.det(R).numpy(), 1.0, atol=1e-12)
    np.testing.assert_allclose((R @ R.transpose(-1, -2)).numpy(), np.broadcast_to(np.eye(3), (50, 3, 3)), atol=1e-12)


def test_chordal_mean_of_a_rotation_and_its_inverse_is_identity():
    R = torch.as_tensor(Rotation.from_rotvec([[0.2, 0.0, 0.0], [-0.2, 0.0, 0.0]]).as_matrix())
    np.testing.assert_allclose(chordal_mean(R).numpy(), np.eye(3), atol=1e-12)
    Rc = torch.as_tensor(Rotation.from_rotvec([0.1, 0.5, -0.3]).as_matrix())
    np.testing.assert_allclose(chordal_mean(Rc.expand(4, 3, 3)).numpy(), Rc.numpy(), atol=1e-12)


# --- ResidualNetworks -------------------------------------------------------------------------


def _small_net(orientation=True, seed=0):
    torch.manual_seed(seed)
    net = ResidualNetworks(hidden_pos=(16, 8), hidden_rot=(16, 8), orientation=orientation)
    rng = np.random.default_rng(seed)
    net.set_scalers(rng.normal(size=90) * 0.1, rng.uniform(0.5, 1.5, size=90), [1.0, -2.0, 0.5], [0.1, 0.2, 0.3])
    if orientation:
        net.orientation.set_reference(Rotation.from_rotvec([0.01, 0.02, -0.01]).as_matrix(), 1e-3)
    return net.eval()


def test_forward_shapes_dtypes_and_scalers():
    net = _small_net()
    q = np.random.default_rng(3).uniform(-3, 3, size=(11, 6))
    dP, dR = net(q)
    assert dP.shape == (11, 3) and dP.dtype == torch.float64
    assert dR.shape == (11, 3, 3) and dR.dtype == torch.float64
    assert next(net.position.parameters()).dtype == torch.float32
    np.testing.assert_allclose(torch.linalg.det(dR).detach().numpy(), 1.0, atol=1e-12)
    # output scaler: ΔP = mean + std · branch(features)
    x = net.features(q)
    raw = net.position(x).double()
    np.testing.assert_allclose(dP.detach().numpy(), (torch.tensor([1.0, -2.0, 0.5]) + torch.tensor([0.1, 0.2, 0.3]) * raw).detach().numpy(), atol=1e-12)
    # input scaler: features = (encode − mean) / std
    ref = (encode_joints_naive(q) - net.x_mean.numpy()) / net.x_std.numpy()
    np.testing.assert_allclose(x.numpy(), ref, rtol=1e-6, atol=1e-6)


def test_untrained_orientation_starts_near_reference():
    net = _small_net()
    _, dR = net.predict(np.zeros((4, 6)))
    R0 = net.orientation.R0.numpy()
    ang = np.linalg.norm(Rotation.from_matrix(dR @ R0.T).as_rotvec(), axis=-1)
    assert np.all(ang < 1e-3)  # within the spread S = 1e-3 of the reference


def test_position_only_model_has_identity_rotation():
    net = _small_net(orientation=False)
    assert net.orientation is None and not net.config()["orientation"]
    dP, dR = net.predict(np.zeros((3, 6)))
    assert dP.shape == (3, 3)
    np.testing.assert_array_equal(dR, np.broadcast_to(np.eye(3), (3, 3, 3)))
    assert not any(k.startswith("orientation") for k in net.to_arrays())


def test_features_reject_wrong_joint_count():
    with pytest.raises(DataError, match=r"expected shape \(N, 6\)"):
        _small_net().features(np.zeros((2, 5)))


@pytest.mark.parametrize("orientation", [True, False])
def test_arrays_round_trip_through_npz_gives_identical_outputs(tmp_path, orientation):
    net = _small_net(orientation)
    path = tmp_path / "networks.npz"
    np.savez(path, **net.to_arrays())
    cfg = json.loads(json.dumps(net.config()))
    with np.load(path, allow_pickle=False) as arrays:
        back = ResidualNetworks.from_arrays(arrays, cfg)
    q = np.random.default_rng(4).uniform(-3, 3, size=(9, 6))
    a, b = net.predict(q), back.predict(q)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert back.config() == net.config()


def test_from_arrays_reports_damaged_files():
    net = _small_net()
    arrays = net.to_arrays()
    cfg = net.config()
    with pytest.raises(ModelFileError, match="unknown key"):
        ResidualNetworks.from_arrays(arrays, {**cfg, "depth": 3})
    missing = dict(arrays)
    missing.pop("p_std")
    with pytest.raises(ModelFileError, match="missing"):
        ResidualNetworks.from_arrays(missing, cfg)
    with pytest.raises(ModelFileError, match="expected shape"):
        ResidualNetworks.from_arrays(arrays, {**cfg, "hidden_pos": [16, 9]})
    bad = dict(arrays)
    bad["x_std"] = np.full(90, np.nan)
    with pytest.raises(ModelFileError, match="NaN"):
        ResidualNetworks.from_arrays(bad, cfg)
    assert issubclass(ModelFileError, ArmcalError)



def _modified_robot():
    from armcal.model.robot import Joint, Robot

    rows = [(0.0, 0.0, 400.0, 5.0, 0.0), (150.0, -90.0, 0.0, -90.0, 0.0), (600.0, 0.0, 0.0, 3.0, 0.4), (120.0, -90.0, 640.0, 0.0, 0.0), (0.0, 90.0, 0.0, -2.0, 0.0), (0.0, -90.0, 0.0, 180.0, 0.0)]
    return Robot("test_modified", tuple(Joint(a=a, alpha=al, d=d, theta=th, beta=be, min=-170.0, max=170.0) for a, al, d, th, be in rows), convention="modified")


@pytest.mark.parametrize("convention", ["standard", "modified"])
@pytest.mark.parametrize("orientation", [True, False])
def test_hybrid_forward_numpy_twin_agrees_with_the_torch_pass(convention, orientation):
    """The few-pose NumPy path of HybridForward (Calibrator.predict's fast path) gives the torch
    forward's poses to 1e-9 mm / 1e-12, and declines (None) outside the trained region."""
    from armcal.learning.forward import HybridForward, JointRegion
    from armcal.model.robot import load_robot

    robot = load_robot("staubli_tx2_90l") if convention == "standard" else _modified_robot()
    torch.manual_seed(0)
    nets = ResidualNetworks(orientation=orientation).eval()
    with torch.no_grad():  # visible corrections: a last layer of full size and non-zero scalers
        for branch in [nets.position] + ([nets.orientation] if orientation else []):
            branch.net[-1].weight.mul_(10.0)
    nets.set_scalers(torch.linspace(-0.2, 0.2, 90, dtype=torch.float64), torch.linspace(0.5, 1.5, 90, dtype=torch.float64), [0.1, -0.2, 0.3], [0.5, 0.4, 0.3])
    rng = np.random.default_rng(1)
    q = rng.uniform(-1.0, 1.0, (7, 6))
    region = JointRegion(np.zeros(6), np.full(6, 1.2))
    model = HybridForward(robot, None, nets, {"position": "network", "orientation": "network" if orientation else None}, region)
    tool = torch.as_tensor(pose_from(rng), dtype=torch.float64)
    base = torch.as_tensor(pose_from(rng), dtype=torch.float64)
    for b in (None, base.expand(7, 4, 4)):
        with torch.inference_mode():
            T = model(torch.as_tensor(q), tool.expand(7, 4, 4), b).numpy()
        Tn = model.forward_numpy(q, tool.expand(7, 4, 4).numpy(), None if b is None else b.numpy())
        assert np.abs(Tn[:, :3, 3] - T[:, :3, 3]).max() < 1e-9
        assert np.abs(Tn[:, :3, :3] - T[:, :3, :3]).max() < 1e-12
        assert np.abs(T[:, :3, 3] - model.skeleton_pose(torch.as_tensor(q), tool.expand(7, 4, 4))[0].detach().numpy()).max() > 1e-3  # corrections are on
    q_out = q.copy()
    q_out[3, 2] = 1.25  # inside the fade band: the torch pass fades, the twin declines
    assert model.forward_numpy(q_out, tool.expand(7, 4, 4).numpy()) is None


def pose_from(rng) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    T[:3, 3] = rng.normal(scale=100.0, size=3)
    return T
