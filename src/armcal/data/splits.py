"""Splits of a campaign for experiments: joining campaigns, train / validation / test splits,
and the arrangement that makes a calibrator hold out exactly a given validation part.

Used by :mod:`armcal.experiments.compare`, :mod:`armcal.experiments.tune` and
:mod:`armcal.experiments.paper_sim`, so that every experiment splits the same way.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from armcal.data.measurements import Measurements, pose_groups, split_rows
from armcal.errors import ArmcalError, DataError

__all__ = ["concat_measurements", "calibration_split", "experiment_split", "stratified_split"]


def concat_measurements(*parts: Measurements) -> Measurements:
    """The rows of ``parts`` one after the other (all with or all without orientation)."""
    if not parts:
        raise ArmcalError("concat_measurements: give at least one campaign")
    orient = {p.has_orientation for p in parts}
    if len(orient) > 1:
        raise DataError("cannot join campaigns with and without orientation: drop the orientation columns of one, or add them to the other")
    extras = [p.extra for p in parts]
    extra = None
    if all(e is not None for e in extras) and len({tuple(e.columns) for e in extras}) == 1:
        extra = pd.concat(extras, ignore_index=True)
    return Measurements(
        q=np.concatenate([p.q for p in parts]),
        position=np.concatenate([p.position for p in parts]),
        rotation=np.concatenate([p.rotation for p in parts]) if parts[0].has_orientation else None,
        session=np.concatenate([p.session for p in parts]),
        target=np.concatenate([p.target for p in parts]),
        extra=extra,
        source=parts[0].source,
        meta={k: v for k, v in parts[0].meta.items() if k != "file_rows"},  # file rows of one part mean nothing in the whole
    )


def calibration_split(train: Measurements, val: Measurements, seed: int) -> tuple[Measurements, float]:
    """Train + validation arranged so that a :class:`~armcal.calibrator.Calibrator` with
    ``val_fraction`` and ``seed`` holds out exactly the rows of ``val``.

    The calibrator splits its data with ``Measurements.split((1 − f, f), seed)``, a seeded
    permutation; this places the training rows at the positions the permutation sends to the
    first part and the validation rows at the others.

    Returns:
        ``(data, val_fraction)`` with ``data.split((1 − f, f), seed)`` = (train rows, val rows)
        (each in the order of ``data``).
    """
    n_tr, n_va = train.n, val.n
    n = n_tr + n_va
    f = n_va / n if n else 0.0
    if n_tr < 1 or not 0.0 < f < 0.5:
        raise DataError(f"the validation part must be a share in (0, 0.5) of train + validation, found {n_va} validation rows of {n}; use more data")
    both = concat_measurements(train, val)
    groups = pose_groups(both.q)
    if int(groups.max()) + 1 < n:  # poses measured more than once: the split keeps each pose's rows together
        order = _pose_arrangement(groups, n_tr, seed)
    else:
        perm = np.random.default_rng(seed).permutation(n)
        cut = int(np.round(np.cumsum([1.0 - f, f])[:-1] * n)[0])
        if cut != n_tr:  # pragma: no cover - the rounding of n_tr / n always gives n_tr back
            raise ArmcalError(f"internal: split cut {cut} != {n_tr} training rows")
        order = np.empty(n, dtype=np.int64)
        order[perm[:cut]] = np.arange(n_tr)
        order[perm[cut:]] = n_tr + np.arange(n_va)
    data = both.subset(order)
    got = split_rows(data.q, (1.0 - f, f), seed)[0]
    if got.size != n_tr or not np.array_equal(np.sort(order[got]), np.arange(n_tr)):  # pragma: no cover - the arrangement's contract
        raise ArmcalError("internal: the arranged campaign does not split back into the given training rows")
    return data, f


def _pose_arrangement(groups: np.ndarray, n_tr: int, seed: int) -> np.ndarray:
    """The row order (indices into train + validation, train's ``n_tr`` rows first) whose
    pose-keeping split (:func:`~armcal.data.measurements.split_rows`) gives the training rows
    back: the poses laid out one after the other, so that their ids (order of first appearance)
    are the positions the seeded permutation of the poses sends the training poses to first."""
    train_poses = np.unique(groups[:n_tr])
    val_poses = np.unique(groups[n_tr:])
    if np.intersect1d(train_poses, val_poses).size:
        raise DataError("the training and validation parts share a pose (rows with the same joints on both sides): "
                        "split by pose, e.g. with Measurements.split or armcal split")
    poses = len(train_poses) + len(val_poses)
    slot = np.random.default_rng(seed).permutation(poses)  # slot[r]: the id of the pose drawn r-th
    ids = np.empty(poses, dtype=np.int64)  # the id each pose will carry
    ids[np.r_[train_poses, val_poses]] = slot
    return np.argsort(ids[groups], kind="stable")


def experiment_split(data: Measurements, test: Measurements | None, seed: int, fractions=(0.7, 0.15, 0.15)) -> tuple[Measurements, Measurements, Measurements]:
    """(train, val, test): a seeded split of ``data`` in ``fractions`` (train, val, test), or,
    with a separate ``test`` campaign, ``data`` split into train and val in the ratio of the
    first two fractions."""
    fr = tuple(float(x) for x in fractions)
    if test is None:
        parts = data.split(fr, seed=seed)
    else:
        a, b = fr[0], fr[1]
        parts = [*data.split((a / (a + b), b / (a + b)), seed=seed), test]
    names = ("training", "validation", "test")
    for name, part in zip(names, parts):
        if part.n < 2:
            raise DataError(f"the {name} part has {part.n} poses: {data.n} poses are too few to split {'/'.join(f'{x:g}' for x in fr)}; use more data")
    if test is not None and test.has_orientation != data.has_orientation:
        raise DataError("the training file and the test file must both have orientation columns or both have none")
    return parts[0], parts[1], parts[2]


def stratified_split(meas: Measurements, test_fraction: float, seed: int = 0) -> tuple[Measurements, Measurements]:
    """(train, test) rows of ``meas``: each session × target group split in the same proportion.

    Every group gives ``round(test_fraction · group size)`` rows to the test part, drawn by one
    ``numpy.random.default_rng(seed)`` (groups in order of first appearance), so the same seed
    gives the same split. A pose measured more than once in a group
    (:func:`~armcal.data.measurements.pose_groups`) goes to one part with all its rows: its
    poses are drawn until the test rows come nearest to that count. Both parts keep the file's
    row order.
    """
    rng = np.random.default_rng(seed)
    keys = np.char.add(np.char.add(meas.session.astype(str), "\x00"), meas.target.astype(str))
    _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    poses = pose_groups(meas.q)
    test = []
    for g in np.argsort(first):
        rows = np.flatnonzero(inverse == g)
        k = int(round(test_fraction * len(rows)))
        ids, at = np.unique(poses[rows], return_index=True)
        if len(ids) == len(rows):  # no repeated pose in the group: rows are drawn (as armcal always drew them)
            test.append(rng.permutation(rows)[:k])
            continue
        drawn = ids[np.argsort(at)][rng.permutation(len(ids))]  # the group's poses (first appearance), in drawn order
        sizes = np.array([np.count_nonzero(poses[rows] == p) for p in drawn])
        m = int(np.abs(np.r_[0, np.cumsum(sizes)] - k).argmin())  # the number of poses whose rows come nearest to k
        test.append(rows[np.isin(poses[rows], drawn[:m])])
    mask = np.zeros(meas.n, dtype=bool)
    mask[np.concatenate(test)] = True
    return meas.subset(~mask), meas.subset(mask)
