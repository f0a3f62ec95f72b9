"""How far the reference outputs moved: the largest difference per array family.

    .venv/bin/python benchmarks/reference_diff.py DIR [--save NEW.npz]

``benchmarks/reference_outputs.py compare DIR`` says which arrays are no longer equal; a change
that moves numbers only by rounding (another summation order, a fused kernel) makes many of them
differ. This recomputes the same outputs (``reference_outputs.collect``) and prints, per family
(the key's first two parts and its last: ``comp/default/*/q`` gathers the default model's
compensation scenarios, ``hybrid/fit/predict_P`` stays one array), the number of differing arrays and the largest absolute difference of a float array, and
any non-float array (statuses, reasons, iterations) that differs at all, with its count of
differing entries. ``--save`` keeps the recomputed outputs for a second look.
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from reference_outputs import _equal, collect  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dir", help="the directory given to reference_outputs.py save")
    ap.add_argument("--save", help="also write the recomputed outputs to this .npz")
    args = ap.parse_args(argv)
    out = collect()
    if args.save:
        np.savez_compressed(args.save, **out)
    with np.load(Path(args.dir) / "reference.npz") as z:
        ref = {k: z[k] for k in z.files}
    common = sorted(set(ref) & set(out))
    families: dict = defaultdict(lambda: [0, 0, 0.0])
    exact: list[str] = []
    for k in common:
        a, b = ref[k], out[k]
        parts = k.split("/")
        fam = "/".join(parts[:2] + ["*"] * (len(parts) > 3) + parts[-1:]) if len(parts) > 2 else k  # comp/default/*/q: a model's scenarios together
        families[fam][0] += 1
        if _equal(a, b):
            continue
        families[fam][1] += 1
        if a.shape == b.shape and a.dtype.kind == "f" and b.dtype.kind == "f":
            d = np.abs(a - b)
            d = d[~(np.isnan(a) & np.isnan(b))]
            families[fam][2] = max(families[fam][2], float(d.max()) if d.size else 0.0)
        else:
            n = int(np.sum(a != b)) if a.shape == b.shape else -1
            exact.append(f"{k}: {'shape ' + str(a.shape) + ' vs ' + str(b.shape) if n < 0 else str(n) + ' entries differ'}")
    n_diff = sum(v[1] for v in families.values())
    print(f"{len(common) - n_diff} of {len(common)} arrays equal; {n_diff} differ; missing {len(set(ref) - set(out))}, new {len(set(out) - set(ref))}")
    for fam, (n, nd, m) in sorted(families.items()):
        if nd:
            print(f"  {fam}: {nd} of {n} differ, max |Δ| = {m:.3g}")
    print("non-float arrays that differ: " + ("none" if not exact else ""))
    for line in exact:
        print("  " + line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
