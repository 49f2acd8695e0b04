"""Copy a finished training run into the package as a shipped agent, with a `shipped.json` provenance record.

    python scripts/ship_agent.py results/walker2d-v5-hours/runs/gpdp-seed0 --kind gpdp \
        --trained-by "gpdp reproduce --preset hours (at 58ccd13)" \
        --results results/walker2d-v5-hours/results.json

writes src/gpdp/assets/<env_id>/<kind>/ (agent.json, agent.msgpack and, for GPDP, guidance.npz; nothing else:
the optimiser state, snapshots and logs stay in the run folder) and refuses to overwrite a shipped agent unless
--force. The record names the source run, the training command and commit, the number of updates, the dataset
hash and recipe, the parameter hash, and the run's committed evaluation, so `gpdp info gpdp:Walker2d-v5` can
say where the agent came from and a reader can check the shipped numbers against results/.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FILES = {"gpdp": ("agent.json", "agent.msgpack", "guidance.npz"), "dql": ("agent.json", "agent.msgpack")}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path, help="finished run folder (agent.json, agent.msgpack[, guidance.npz])")
    ap.add_argument("--kind", choices=sorted(FILES), required=True)
    ap.add_argument("--trained-by", required=True, help="the command (and commit) that trained the run")
    ap.add_argument("--guidance-by", default=None, help="the command (and commit) that fitted its guidance")
    ap.add_argument("--results", type=Path, required=True,
                    help="the committed results.json (gpdp reproduce) that holds the run's evaluation")
    ap.add_argument("--why", default="training seed 0 of the run, fixed before any evaluation (the first seed, "
                    "not the best)", help="why this run was chosen")
    ap.add_argument("--force", action="store_true", help="replace an agent already shipped")
    args = ap.parse_args()

    sys.path.insert(0, str(ROOT / "src"))
    from gpdp.checkpoint import load_params, params_hash

    header = json.loads((args.run / "agent.json").read_text())
    if header.get("kind") != args.kind:
        raise SystemExit(f"{args.run} holds a {header.get('kind')} agent, not {args.kind}")
    params, _ = load_params(args.run, "agent", kind=args.kind)
    dest = ROOT / "src" / "gpdp" / "assets" / header["env_id"] / args.kind
    if dest.exists() and not args.force:
        raise SystemExit(f"{dest} exists; pass --force to replace it")
    table = json.loads(args.results.read_text())
    algo = {"gpdp": "GPDP", "dql": "D-QL"}[args.kind]
    recs = table["records"].get(algo, [])
    mine = [r for r in recs if r["training_seed"] == header.get("seed")]
    if len(mine) != 1:
        raise SystemExit(f"{args.results} holds no {algo} record of training seed {header.get('seed')}")
    evaluation = mine[0]
    summary = {c: {k: evaluation["conditions"][c][k] for k in ("average", "maximum", "minimum", "std")}
               for c in ("normal", "shifted")}
    record = {
        "name": f"{args.kind}:{header['env_id']}",
        "source_run": str(args.run),
        "why_this_run": args.why,
        "trained_by": args.trained_by,
        # the header is rewritten by a guidance refit, so its commit is that of the last write, not of training
        "header_written_at_commit": header.get("provenance", {}).get("git_commit"),
        "run_history": header.get("run_history"),
        "guidance_by": args.guidance_by,
        "updates": header.get("trained_steps"),
        "training_seed": header.get("seed"),
        "dataset_hash": header.get("dataset_hash"),
        "dataset_recipe": f"gpdp collect dataset --policy {header['env_id']} --size 1000000 --seed 0 "
                          "(the shipped SAC agent's medium-expert recipe, docs/protocol.md)",
        "params_hash": params_hash(params),
        "evaluation_record": {"results": str(args.results), "algorithm": algo, "training_seed": header.get("seed")},
        "evaluation_episode_seeds": evaluation["conditions"]["normal"].get("episode_seeds", "protocol"),
        "evaluation": summary,
        "shipped_from_commit": subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True,
                                            text=True).stdout.strip(),
    }
    record["all_training_seeds"] = {
        "results": str(args.results), "preset": table["preset"]["name"], "seeds": [r["training_seed"] for r in recs],
        "averages": {c: [round(r["conditions"][c]["average"], 1) for r in recs] for c in ("normal", "shifted")}}
    tmp = dest.with_name(dest.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for name in FILES[args.kind]:
        shutil.copy2(args.run / name, tmp / name)
    (tmp / "shipped.json").write_text(json.dumps(record, indent=2) + "\n")
    shutil.rmtree(dest, ignore_errors=True)
    tmp.rename(dest)
    size = sum(f.stat().st_size for f in dest.iterdir())
    print(f"shipped {record['name']} from {args.run} into {dest} ({size / 1e6:.2f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
