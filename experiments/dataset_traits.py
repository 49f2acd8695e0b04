"""What the behaviour agent put into a medium-expert dataset: for each dataset, how many expert (SAC-S) episodes
fall (terminate) and at which step (the median, 5th and 95th percentile length of the terminated ones), the
expert half's lowest and 5th-percentile returns, and the fraction of expert steps whose
action is saturated (|a| > 0.99 in any component counts per component, in the normalised action space), and
for the planar runners how many states of each half are tilted forward and still (the torso's pitch, observation
1, above 0.75 rad and the forward speed below 0.5: where HalfCheetah's stuck shifted episodes end,
results/tasks/README.md).

    python experiments/dataset_traits.py results/walker2d-v5-hours/dataset.npz \
        results/walker2d-v5-authors/dataset.npz results/walker2d-v5-authors-starts/dataset.npz

Prints a markdown table. Reads the datasets only.
"""

from __future__ import annotations

import sys

import numpy as np

from gpdp.collect import EXPERT
from gpdp.data import OfflineDataset
from gpdp.envs import forward_speed_index


def traits(path: str) -> dict:
    ds = OfflineDataset.load(path)
    src = ds.episode_sources()
    if src is None:
        raise SystemExit(f"dataset_traits: error: {path} has no source labels (not a gpdp medium-expert dataset)")
    expert = src == EXPERT
    terminated = ds.terminations[ds.episode_ends - 1].astype(bool)
    returns = ds.episode_returns()
    low = np.asarray(ds.metadata["action_low"], np.float32)
    high = np.asarray(ds.metadata["action_high"], np.float32)
    acts = ds.actions[ds.sources == EXPERT]
    normalised = 2.0 * (acts - low) / (high - low) - 1.0
    lengths = np.diff(np.r_[0, ds.episode_ends])[expert & terminated]
    fall = np.percentile(lengths, [50, 5, 95]) if lengths.size else None
    speed = forward_speed_index(str(ds.metadata.get("env_id", "")))
    still = None
    if speed is not None:
        o = ds.observations
        tilted_still = (o[:, 1] > 0.75) & (np.abs(o[:, speed]) < 0.5)
        still = [int(tilted_still[ds.sources == EXPERT].sum()), int(tilted_still[ds.sources != EXPERT].sum())]
    return {"tilted_still": still,"fall_steps": None if fall is None else [float(x) for x in fall],
            "episodes": int(expert.sum()), "terminated": int(terminated[expert].sum()),
            "min": float(returns[expert].min()), "p5": float(np.percentile(returns[expert], 5)),
            "saturated": float(np.mean(np.abs(normalised) > 0.99)), "hash": ds.content_hash()[:8]}


def main(paths: list[str]) -> int:
    from gpdp.errors import GPDPError

    if not paths or any(p in ("-h", "--help") for p in paths):
        print(__doc__)
        return 0 if paths else 2
    try:
        rows = [(p, traits(p)) for p in paths]  # every dataset read before the table starts
    except GPDPError as exc:
        print(f"dataset_traits: error: {exc}", file=sys.stderr)
        return 2
    print("| dataset | hash | expert episodes | of them terminated | their length: median [5th, 95th percentile] | "
          "lowest expert return | 5th percentile | "
          "saturated expert action components | states tilted forward and still: expert / medium half |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|")
    for p, t in rows:
        fall = "-" if t["fall_steps"] is None else "{:.0f} [{:.0f}, {:.0f}]".format(*t["fall_steps"])
        print(f"| {p} | {t['hash']} | {t['episodes']} | {t['terminated']} | {fall} | {t['min']:.0f} | {t['p5']:.0f} | "
              f"{100 * t['saturated']:.1f} % | "
              + ("-" if t["tilted_still"] is None else "{:,} / {:,}".format(*t["tilted_still"])) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
