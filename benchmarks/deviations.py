"""How much two known differences from the paper change PnF, measured on a trained model of a study.

    python benchmarks/deviations.py results/cpu-v2 pointmaze-umaze-v0/pnf-qgrad/seed0 \\
        --out benchmarks/results/deviations-umaze-pnf-qgrad-seed0.json

docs/fidelity.md ("Other differences") names them; this measures each on ``--n`` dataset states of the run's own
model and dataset (the study's stored copy):

1. **The Q-gradient at a sampled action.** ``COMBO.policy_q_value`` differentiates Q(s, a) at the policy's
   reparameterised sample; the paper writes ∇ₛQ(s, π(s)). Per state: the cosine between the projected gradient at
   the deterministic action tanh(μ(s)) and at a sampled one, the cosine between two sampled ones (the sampling
   noise alone) and the norm of the sampled gradient over the deterministic one.
2. **The filter's uncertainty over every predicted dimension.** ``max_deviation`` is the norm over all of Δs; the
   paper's Maze2D observation is position and velocity only (PnF's movable dimensions here). On the seen states and
   on PnF-Qgrad's candidates (the run's ``delta_max`` / ``n_steps``): the rank correlation of the two uncertainties,
   and how many candidates the two bands (each the 0.25 / 0.75 quantiles of its own u over the seen states) decide
   differently.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

REPO_ROOT = Path(__file__).resolve().parent.parent
if str(REPO_ROOT) not in sys.path:  # `python benchmarks/deviations.py` from a checkout that is not pip-installed
    sys.path.insert(0, str(REPO_ROOT))

import numpy as np  # noqa: E402
import torch as th  # noqa: E402
from scipy.stats import spearmanr  # noqa: E402

from benchmarks import run as bench  # noqa: E402
from sb3_pnf.pnf.augment import perturbation_candidates, q_gradient  # noqa: E402
from sb3_pnf.study.folder import StudyFolder  # noqa: E402
from sb3_pnf.study.report import collect_results, load_study_model  # noqa: E402
from sb3_pnf.study.reproduce import find_run  # noqa: E402
from sb3_pnf.study.spec import load_study  # noqa: E402


def _summary(values: th.Tensor) -> dict[str, float]:
    v = values.double().cpu().numpy()
    return {"median": float(np.median(v)), "p10": float(np.quantile(v, 0.1)), "p90": float(np.quantile(v, 0.9))}


def gradient_at_sampled_action(model: Any, states: th.Tensor) -> dict[str, Any]:
    """Cosines of the projected ∇ₛQ at sampled actions against the deterministic action's (item 1)."""
    space = model.perturbation_space

    def q_deterministic(s: th.Tensor) -> th.Tensor:
        return model.critic.q_values(s, model.actor(s, deterministic=True)).mean(dim=0).squeeze(-1)

    g_det = space.project(q_gradient(q_deterministic, states))
    g_a = space.project(q_gradient(model.policy_q_value, states))
    g_b = space.project(q_gradient(model.policy_q_value, states))
    cos = th.nn.functional.cosine_similarity
    return {
        "cosine_sampled_vs_deterministic": _summary(cos(g_a, g_det, dim=1)),
        "cosine_two_samples": _summary(cos(g_a, g_b, dim=1)),
        "norm_sampled_over_deterministic": _summary(g_a.norm(dim=1) / g_det.norm(dim=1).clamp_min(1e-12)),
    }


def uncertainty_over_the_state(model: Any, states: th.Tensor) -> dict[str, Any]:
    """Every predicted dimension against PnF's movable ones, on seen states and on PnF-Qgrad's candidates (item 2)."""
    space = model.perturbation_space
    dynamics = model.dynamics
    movable = space.movable.to(states.device)

    def both(s: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        with th.no_grad():
            x = dynamics._normalize(s, model.actor(s, deterministic=True))
            mean, _ = dynamics._elite_forward(x) if model.uncertainty_members == "elites" else dynamics.model(x)
            deviation = mean[..., : dynamics.obs_dim] - mean[..., : dynamics.obs_dim].mean(dim=0, keepdim=True)
            return deviation.norm(dim=-1).amax(dim=0), deviation[..., movable].norm(dim=-1).amax(dim=0)

    seen_all, seen_state = both(states)
    candidates = perturbation_candidates(states, model.policy_q_value, model.perturb_steps, model.delta_max, "qgrad",
                                         model.sign, space=space).detach()  # fmt: skip
    cand_all, cand_state = both(candidates)
    q = th.tensor(model.filter_quantiles, dtype=seen_all.dtype)
    low_all, high_all = th.quantile(seen_all, q)
    low_state, high_state = th.quantile(seen_state, q)
    pass_all = (cand_all > low_all) & (cand_all < high_all)
    pass_state = (cand_state > low_state) & (cand_state < high_state)
    return {
        "spearman_seen": float(spearmanr(seen_all.numpy(), seen_state.numpy()).statistic),
        "spearman_candidates": float(spearmanr(cand_all.numpy(), cand_state.numpy()).statistic),
        "acceptance_every_dimension": float(pass_all.float().mean()),
        "acceptance_state_dimensions": float(pass_state.float().mean()),
        "candidates_decided_differently": float((pass_all != pass_state).float().mean()),
        "candidates": int(candidates.shape[0]),
        "movable_dimensions": [int(i) for i in th.nonzero(movable).flatten()],
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("study", type=Path, help="a study folder (its stored dataset and the run's model here)")
    parser.add_argument("run", help="a finished COMBOPnF run of it: TASK/VARIANT/seedN")
    parser.add_argument("--n", type=int, default=5000, help="dataset states (default 5000)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    folder = StudyFolder(args.study, load_study(args.study / "study.yml"))
    folder.reload()
    spec = find_run(folder, args.run)
    result = next(r for r in collect_results(folder) if r.spec.storage_id == spec.storage_id)
    model = load_study_model(folder, result)
    if model is None or not hasattr(model, "perturbation_space"):
        parser.error(f"{args.run}: no trained COMBOPnF model (or its stored dataset) in {args.study}")
    th.manual_seed(args.seed)
    model.policy.set_training_mode(False)
    states = model.dataset.sample_observations(args.n)
    out = {
        "run": spec.run_id,
        "settings": {"delta_max": model.delta_max, "n_steps": model.perturb_steps, "members": model.uncertainty_members},
        "gradient_at_sampled_action": gradient_at_sampled_action(model, states),
        "uncertainty_over_the_state": uncertainty_over_the_state(model, states),
        "metadata": bench.metadata(th.device("cpu")),
    }
    print(json.dumps({k: v for k, v in out.items() if k != "metadata"}, indent=2))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
