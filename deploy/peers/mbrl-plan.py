#!/usr/bin/env python3
"""The planning peer for hobble's `bench plan`: mbrl-lib 0.2.0's PETS planner (its
TrajectoryOptimizerAgent over CEMOptimizer, or ICEMOptimizer with --optimizer icem, scoring
candidates with ModelEnv.evaluate_action_sequences on TS-inf particles) on an untrained
GaussianMLP ensemble at hobble's shape, timed per replan as `hobble bench plan` times its own
(the cost does not depend on the weights).

Shape (hobble's `paper` preset): 5 members x 4 hidden layers of 200 swish units, model input 40
(hobble: 24 state numbers, the 8-motor damage vector, 8 actions; here a 32-number observation
and 8 actions), 200 candidates x 20 particles x horizon 30 x 5 iterations, elite share 0.2,
momentum 0.1. The model predicts the 32 observation numbers (hobble: 26), so its output layer is
200 x 64 instead of 200 x 52, ~2% of the forward FLOPs. Reward: the first observation number's
change (forward progress); termination: the third below 0.15 (a fall), as hobble's planner
charges one.

Set-up (Python 3.10; hydra-core 1.0.3, which mbrl 0.2.0 pins, breaks on 3.11):
    python3.10 -m venv /tmp/mbrl-venv && /tmp/mbrl-venv/bin/pip install "pip<24.1" \
      && /tmp/mbrl-venv/bin/pip install torch mbrl==0.2.0
Run: /tmp/mbrl-venv/bin/python deploy/peers/mbrl-plan.py [--replans 5] [--threads 2]
       [--optimizer cem|icem] [--candidates 200] [--particles 20] [--horizon 30] [--iterations 5]
       [--json]
Side by side with hobble, alternating: deploy/peers/plan-ab (see BENCHMARKS.md).
"""

import argparse
import json
import time

import gymnasium as gym
import numpy as np
import omegaconf
import torch

import mbrl
import mbrl.models
import mbrl.planning

MEMBERS, HIDDEN, LAYERS, OBS, ACTIONS = 5, 200, 4, 32, 8


class Shapes(gym.Env):
    """Only the spaces: ModelEnv and the agent's config read them, nothing steps it."""

    def __init__(self):
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (OBS,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (ACTIONS,), dtype=np.float32)


def reward_fn(action, next_obs):
    return next_obs[:, :1]


def termination_fn(action, next_obs):
    return next_obs[:, 2:3] < 0.15


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--replans", type=int, default=5, help="timed replans")
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    parser.add_argument("--optimizer", choices=["cem", "icem"], default="cem")
    parser.add_argument("--candidates", type=int, default=200)
    parser.add_argument("--particles", type=int, default=20)
    parser.add_argument("--horizon", type=int, default=30)
    parser.add_argument("--iterations", type=int, default=5)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    env = Shapes()
    network = mbrl.models.GaussianMLP(
        in_size=OBS + ACTIONS,
        out_size=OBS,
        device="cpu",
        num_layers=LAYERS,
        ensemble_size=MEMBERS,
        hid_size=HIDDEN,
        propagation_method="fixed_model",
        activation_fn_cfg={"_target_": "torch.nn.SiLU"},
    )
    dynamics = mbrl.models.OneDTransitionRewardModel(
        network, target_is_delta=True, normalize=True, learned_rewards=False
    )
    model_env = mbrl.models.ModelEnv(
        env, dynamics, termination_fn, reward_fn, generator=torch.Generator().manual_seed(0)
    )
    optimizer = {
        "_target_": "mbrl.planning.CEMOptimizer",
        "num_iterations": args.iterations,
        "elite_ratio": 0.2,
        "population_size": args.candidates,
        "alpha": 0.1,
        "lower_bound": "???",
        "upper_bound": "???",
        "return_mean_elites": True,
        "device": "cpu",
        "clipped_normal": False,
    }
    if args.optimizer == "icem":
        optimizer.pop("clipped_normal")
        optimizer.update(
            {
                "_target_": "mbrl.planning.ICEMOptimizer",
                "population_decay_factor": 1.25,
                "colored_noise_exponent": 2.0,
                "keep_elite_frac": 0.3,
                "population_size_module": MEMBERS,
            }
        )
    agent_cfg = omegaconf.OmegaConf.create(
        {
            "_target_": "mbrl.planning.TrajectoryOptimizerAgent",
            "action_lb": "???",
            "action_ub": "???",
            "planning_horizon": args.horizon,
            "optimizer_cfg": optimizer,
            "replan_freq": 1,
            "verbose": False,
        }
    )
    agent = mbrl.planning.create_trajectory_optim_agent_for_model(
        model_env, agent_cfg, num_particles=args.particles
    )
    obs = np.zeros(OBS, dtype=np.float32)
    obs[2] = 0.3  # standing height: no particle starts fallen
    agent.reset()
    agent.act(obs)  # warm-up
    times = []
    for _ in range(max(1, args.replans)):
        began = time.perf_counter()
        agent.act(obs)
        times.append(time.perf_counter() - began)
    times.sort()
    report = {
        "peer": f"mbrl-lib {mbrl.__version__} {args.optimizer} (torch {torch.__version__}, {args.threads} threads)",
        "candidates": args.candidates,
        "particles": args.particles,
        "horizon": args.horizon,
        "iterations": args.iterations,
        "replans": len(times),
        "replan_ms": 1e3 * times[len(times) // 2],
        "replan_ms_best": 1e3 * times[0],
    }
    if args.json:
        print(json.dumps(report))
    else:
        print(
            f"{report['peer']}: {args.candidates} x {args.particles} x {args.horizon} x "
            f"{args.iterations}: replan {report['replan_ms']:.1f} ms median, "
            f"{report['replan_ms_best']:.1f} ms best over {len(times)}"
        )


if __name__ == "__main__":
    main()
