"""What HCG's bound and curriculum act on in trained runs (``torchrl_hcg.trainers.inspect``).

    python recipes/inspect_hcg.py runs/results_w2/FetchPush-v4/hcg/seed0 [more run folders]
    python recipes/inspect_hcg.py RUN --sir-pool pool   # what the pool's SIR draw would change on that buffer

Each run is restored from its last checkpoint (``load_run``: one collector worker, nothing
written to the run folder, the neighbour index rebuilt from the buffer) and reports, from
replay batches drawn as in training:

* how often Eq. 6 replaces the bootstrap value, for transitions that move the achieved
  goal (the object, in the Fetch object tasks) and for the others (for a run trained with
  ``hcg.lower_bound=false``: what it would replace with the bound on, "counterfactual");
* where the skew of Eq. 8 puts its mass, with p_ve as the run builds it (original and
  hindsight goals) and from hindsight-goal points only;
* how far the curriculum's SIR draw moves the goals from the draw with a flat curriculum
  (HER ``future``): rows whose candidates are all one goal, the effective number of
  candidates, and the total variation distance between the two draws.
"""
from __future__ import annotations

import argparse
import json

import torch

from torchrl_hcg.trainers.inspect import bound_by_motion, curriculum_sources, sir_effect
from torchrl_hcg.trainers.run import load_run
from torchrl_hcg.utils.run_logger import console_logs_to_stderr


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", help="run folders (or their checkpoint/)")
    ap.add_argument("--batches", type=int, default=20, help="replay batches for the bound statistics")
    ap.add_argument("--sir-transitions", type=int, default=20_000, metavar="N",
                    help="transitions whose SIR draw is compared with the flat curriculum's (default 20000)")
    ap.add_argument("--sir-pool", choices=("future", "pool"), default=None,
                    help="the SIR draw under this hcg.candidate_pool instead of the run's, on the same buffer and "
                         "curriculum (what the other pool would change)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help="print one JSON object per run")
    args = ap.parse_args(argv)
    if args.json:
        console_logs_to_stderr()  # stdout: JSON lines only
    torch.set_num_threads(1)
    for run in args.runs:
        torch.manual_seed(args.seed)
        try:
            trainer = load_run(run)
        except FileNotFoundError as err:
            raise SystemExit(str(err)) from None
        try:
            # a run trained without the bound: what the bound would do to its targets
            bound = bound_by_motion(trainer, args.batches, counterfactual=not trainer.loss.use_bound)
            sources = curriculum_sources(trainer, batches=2 * args.batches,
                                         generator=torch.Generator().manual_seed(args.seed))
            sir = sir_effect(trainer, args.sir_transitions, candidate_pool=args.sir_pool,
                             generator=torch.Generator().manual_seed(args.seed))
        except ValueError as err:
            raise SystemExit(f"{run}: {err}") from None
        finally:
            trainer.collector.shutdown()
        if args.json:
            print(json.dumps({"run": str(run), "bound": bound, "curriculum": sources, "sir": sir}))
            continue
        print(f"{run} ({int(bound['transitions'])} transitions, {trainer.counters.env_steps:,} env steps)")
        would = " (counterfactual: the run trained with the bound off)" if bound["counterfactual"] else ""
        print(f"  achieved goal moves in {bound['moving']:.3f} of transitions; Eq. 6 replaces{would} "
              f"{bound['replaced']:.4f} of targets: {bound['replaced_moving']:.4f} of moving, "
              f"{bound['replaced_static']:.4f} of static ones; mean change {bound['replaced_change']:+.3f} "
              f"(|change| {bound['replaced_abs_change']:.3f}, {bound['replaced_lowered']:.2f} of them lowered)")
        idx = sources["index"]
        print(f"  {int(idx['original_clusters'])} of {int(idx['clusters'])} clusters hold >90% original-goal points; "
              f"valid fraction {idx['valid_fraction']:.2f}")
        for name in ("all_points", "hindsight_points"):
            if name not in sources:
                continue
            c = sources[name]
            print(f"  p_ve from {name.replace('_', ' ')} ({int(c['points'])}): "
                  f"entropy p_ve {c['entropy_p_ve']:.2f}, "
                  f"p_he {c['entropy_p_he']:.2f}, p_skewed {c['entropy_p_skewed']:.2f} (max {c['max_entropy']:.2f}); "
                  f"mass on original-goal clusters: p_ve {c['p_ve_on_original']:.2f}, "
                  f"p_he {c['p_he_on_original']:.2f}, p_skewed {c['p_skewed_on_original']:.2f}")
        print(f"  SIR draw (Eq. 8, candidate_pool={sir['candidate_pool']}) on {int(sir['transitions'])} "
              f"transitions, {int(sir['candidates'])} candidates each: "
              f"all candidates one goal in {sir['static_rows']:.3f}; elsewhere ESS {sir['ess']:.2f}, max weight "
              f"{sir['max_weight']:.3f}; moved from the flat draw: {sir['shift_moving']:.3f} of the mass where it can, "
              f"{sir['shift']:.3f} overall, {sir['batch_shift']:.3f} of a batch's goals")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
