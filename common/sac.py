"""SAC for the state-based expert (Stage 1, collect_expert.py), in CleanRL's layout: the critics, the
learner's update, the replay buffer, the shaped reward, the density curriculum and the training
environment. The stage keeps its flow (train_sac reads top to bottom there); these pieces live here
because the benchmarks time them too (benchmarks/bench_collect.py, bench_paper_scale.py,
bench_sac_peer.py). `args` is collect_expert.Args: the fields each piece reads are its own flags.
"""
from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from common.env import STATE_BOUND, STATE_DIM, NavEnv
from common.expert import PATH_STATE_DIM, PlannerExpert, SACActor, StateEncoder, path_features
from common.geometry import DENSITY_RANGE, LAYOUT_SEED_SPLITS, obstacle_clearance, wall_clearance


class SoftQNetwork(nn.Module):
    """Q(s, a): the two-layer state encoder, then the action joins: (B, S), (B, 3) -> (B, 1)."""

    def __init__(self, state_dim: int, action_dim: int, hidden: int):
        super().__init__()
        self.encoder = StateEncoder(state_dim, hidden)
        self.head = nn.Sequential(nn.Linear(hidden + action_dim, hidden), nn.ReLU(), nn.Linear(hidden, 1))

    def forward(self, state, action):
        return self.head(torch.cat([self.encoder(state), action], dim=1))


class CriticEnsemble(nn.Module):
    """N soft Q networks of SoftQNetwork's layout as one batched network: each layer's weights stacked
    (N, in, out), one batched matmul per layer for all members: (B, S), (B, 3) -> (N, B, 1). With
    layer_norm, each hidden layer is normalized (per member affine) before its ReLU."""

    def __init__(self, members: int, state_dim: int, action_dim: int, hidden: int, layer_norm: bool = False):
        super().__init__()
        sizes = [(state_dim, hidden), (hidden, hidden), (hidden + action_dim, hidden), (hidden, 1)]
        bounds = [1 / math.sqrt(fan_in) for fan_in, _ in sizes]  # nn.Linear's default initialization
        self.weights = nn.ParameterList([nn.Parameter(torch.empty(members, i, o).uniform_(-b, b))
                                         for (i, o), b in zip(sizes, bounds)])
        self.biases = nn.ParameterList([nn.Parameter(torch.empty(members, 1, o).uniform_(-b, b))
                                        for (_, o), b in zip(sizes, bounds)])
        self.norms = nn.ParameterList([nn.Parameter(torch.ones(3, members, 1, hidden)),
                                       nn.Parameter(torch.zeros(3, members, 1, hidden))]) if layer_norm else None
        self.members, self.hidden = members, hidden

    def forward(self, state, action):
        x = state.unsqueeze(0).expand(self.members, -1, -1)  # (N, B, S)
        for k, (w, b) in enumerate(zip(self.weights, self.biases)):
            if k == 2:  # the action joins after the two-layer state encoder
                x = torch.cat([x, action.unsqueeze(0).expand(self.members, -1, -1)], dim=2)
            x = torch.baddbmm(b, x, w)  # (N, B, out)
            if k < 3:
                if self.norms is not None:
                    x = F.layer_norm(x, (self.hidden,)) * self.norms[0][k] + self.norms[1][k]
                x = F.relu(x)
        return x

    @torch.no_grad()
    def load_networks(self, networks: list[SoftQNetwork]) -> "CriticEnsemble":
        """Copy separate SoftQNetworks' weights into the members (for tests and comparisons)."""
        layers = lambda q: [q.encoder.net[0], q.encoder.net[2], q.head[0], q.head[2]]  # noqa: E731
        for m, q in enumerate(networks):
            for k, linear in enumerate(layers(q)):
                self.weights[k][m].copy_(linear.weight.T)
                self.biases[k][m, 0].copy_(linear.bias)
        return self


class SACLearner:
    """SAC's update (CleanRL's sac_continuous_action): the critic ensemble and its target, the actor,
    the entropy temperature. One call of `update` is one critic step, plus policy_frequency actor
    steps every policy_frequency-th call (TD3-style delay, compensated), plus the target update. With
    bc_weight > 0 the actor's loss also pulls its deterministic action towards the batch's labels."""

    def __init__(self, args, state_dim: int = STATE_DIM, action_dim: int = 3):
        self.args, self.updates = args, 0
        self.actor = SACActor(state_dim, action_dim, args.hidden)
        self.critic = CriticEnsemble(args.critics, state_dim, action_dim, args.hidden, args.critic_layer_norm)
        self.critic_target = CriticEnsemble(args.critics, state_dim, action_dim, args.hidden, args.critic_layer_norm)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.q_optimizer = torch.optim.Adam(self.critic.parameters(), lr=args.q_lr)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=args.policy_lr)
        self.target_entropy = -float(action_dim)
        self.log_alpha = torch.tensor(math.log(args.alpha), requires_grad=True)
        self.alpha_optimizer = torch.optim.Adam([self.log_alpha], lr=args.q_lr)
        self.alpha = args.alpha

    def target_min(self, q: torch.Tensor) -> torch.Tensor:
        """(N, B, 1) -> (B, 1): the minimum over both critics, or over a random pair of an ensemble (REDQ)."""
        if self.args.critics > 2:
            q = q[torch.randperm(self.args.critics)[:2]]
        return q.min(dim=0).values

    def behaviour_cloning(self, obs, labels, deterministic) -> torch.Tensor:
        """MSE between the actor's deterministic action (B, 3) and the labels on the rows that have one
        (labels NaN elsewhere); 0 when none has."""
        labelled = ~torch.isnan(labels[:, 0])
        if not labelled.any():
            return deterministic.sum() * 0.0
        return F.mse_loss(deterministic[labelled], labels[labelled])

    def pretrain_actor(self, sample, steps: int) -> float:
        """`steps` actor steps of behaviour cloning alone on batches from sample() (obs, ..., labels);
        returns the last loss."""
        loss = torch.tensor(float("nan"))
        for _ in range(steps):
            obs, *_, labels = sample()
            loss = self.behaviour_cloning(obs, labels, torch.tanh(self.actor(obs)[0]))
            self.actor_optimizer.zero_grad()
            loss.backward()
            self.actor_optimizer.step()
        return loss.item()

    def update(self, obs, actions, next_obs, rewards, dones, labels=None) -> None:
        args = self.args
        self.updates += 1
        with torch.no_grad():
            next_actions, next_log_pi, _ = self.actor.get_action(next_obs)
            min_q_next = self.target_min(self.critic_target(next_obs, next_actions)) - self.alpha * next_log_pi
            next_q = rewards + (1 - dones) * args.gamma * min_q_next  # (B, 1)
        q = self.critic(obs, actions)  # (N, B, 1)
        qf_loss = F.mse_loss(q, next_q.expand_as(q), reduction="sum") / len(obs)  # the members' MSEs summed
        self.q_optimizer.zero_grad()
        qf_loss.backward()
        self.q_optimizer.step()
        if self.updates % args.policy_frequency == 0:
            for _ in range(args.policy_frequency):
                pi, log_pi, deterministic = self.actor.get_action(obs)
                q_pi = self.critic(obs, pi)
                q_pi = q_pi.min(dim=0).values if args.critics == 2 else q_pi.mean(dim=0)
                actor_loss = (self.alpha * log_pi - q_pi).mean()
                if args.bc_weight > 0 and labels is not None:  # TD3+BC's form: the critic's scale, detached
                    bc = self.behaviour_cloning(obs, labels, deterministic)
                    actor_loss = actor_loss + args.bc_weight * q_pi.abs().mean().detach() * bc
                self.actor_optimizer.zero_grad()
                actor_loss.backward()
                self.actor_optimizer.step()
                if args.autotune:
                    alpha_loss = (-self.log_alpha.exp() * (log_pi.detach() + self.target_entropy)).mean()
                    self.alpha_optimizer.zero_grad()
                    alpha_loss.backward()
                    self.alpha_optimizer.step()
                    self.alpha = self.log_alpha.exp().item()
        soft_update(self.critic_target, self.critic, args.tau)


class ReplayBuffer:
    """A ring buffer of transitions in preallocated numpy arrays; each may carry a label, the planner's
    clean action at its state (NaN where it has none)."""

    def __init__(self, size: int, state_dim: int, action_dim: int, rng: np.random.Generator):
        self.obs = np.zeros((size, state_dim), np.float32)
        self.next_obs = np.zeros((size, state_dim), np.float32)
        self.actions = np.zeros((size, action_dim), np.float32)
        self.rewards = np.zeros((size, 1), np.float32)
        self.dones = np.zeros((size, 1), np.float32)  # terminations only: truncations bootstrap
        self.labels = np.full((size, action_dim), np.nan, np.float32)
        self.size, self.pos, self.full, self.rng = size, 0, False, rng

    def add(self, obs, next_obs, actions, rewards, dones, labels=None):
        for i in range(len(obs)):
            self.obs[self.pos], self.next_obs[self.pos], self.actions[self.pos] = obs[i], next_obs[i], actions[i]
            self.rewards[self.pos], self.dones[self.pos] = rewards[i], dones[i]
            self.labels[self.pos] = np.nan if labels is None else labels[i]
            self.pos = (self.pos + 1) % self.size
            self.full = self.full or self.pos == 0

    def __len__(self) -> int:
        return self.size if self.full else self.pos

    def sample(self, batch_size: int):
        idx = self.rng.integers(0, len(self), batch_size)
        return [torch.from_numpy(a[idx]) for a in (self.obs, self.actions, self.next_obs, self.rewards, self.dones,
                                                   self.labels)]


def sample_mixed(online: ReplayBuffer, demos: ReplayBuffer | None, batch_size: int, demo_fraction: float):
    """A batch with round(demo_fraction * batch_size) transitions from `demos` and the rest from `online`
    (all from online while there are no demos, all from demos while there is nothing online yet):
    obs, actions, next_obs, rewards, dones, labels."""
    k = int(round(demo_fraction * batch_size)) if demos is not None and len(demos) else 0
    k = batch_size if k and not len(online) else k
    parts = [online.sample(batch_size - k)] + ([demos.sample(k)] if k else [])
    return [torch.cat(columns) for columns in zip(*parts)]


def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """target <- tau * source + (1 - tau) * target, parameter by parameter."""
    with torch.no_grad():
        for t, s in zip(target.parameters(), source.parameters()):
            t.mul_(1 - tau).add_(s, alpha=tau)


def shaped_reward(env_reward: float, progress: float, info: dict, clearance: float, args) -> float:
    """The environment's paper reward (-alpha*d, -10 per hit) plus the documented shaping;
    progress is the goal distance (m) closed this step, clearance the distance (m) from the
    robot's edge to the nearest obstacle or wall."""
    goal_local = info["goal_local"]
    cos_bearing = goal_local[0] / max(float(np.linalg.norm(goal_local)), 1e-6)
    reward = env_reward + args.progress_reward * progress
    reward -= args.heading_reward * (1.0 - cos_bearing) / 2
    reward -= args.proximity_penalty * max(0.0, 1.0 - clearance / args.proximity_margin)
    if info["event"] == "success":
        reward += args.success_bonus
    return reward


def curriculum_density(fraction_done: float, args, rng) -> float:
    ceiling = args.curriculum_start_density + (DENSITY_RANGE[1] - args.curriculum_start_density) * \
        min(fraction_done / max(args.curriculum_fraction, 1e-9), 1.0)
    return float(rng.uniform(DENSITY_RANGE[0], ceiling))


class TrainingEnv(gym.Wrapper):
    """NavEnv as SAC trains in it (ours and the peer benchmark's): each reset draws a goal mode and a
    curriculum density from `rng` on a layout of the training range; each step's reward is
    shaped_reward (the paper's terms plus the shaping), the progress measured as the geodesic distance
    by `planner` (reset on every layout; it also acts during the planner prefill, planning a layout on
    its first action there when the progress is Euclidean). `fraction_done`
    () -> [0, 1] is the training progress that raises the curriculum's density ceiling. With args.path_state
    each observation is extended by path_features (the state is then STATE_DIM + PATH_STATE_DIM)."""

    def __init__(self, args, rng: np.random.Generator, fraction_done=lambda: 0.0):
        super().__init__(NavEnv(obs_mode="state", max_steps=args.max_episode_steps,
                                layout_seed_range=LAYOUT_SEED_SPLITS["expert_train"],
                                distance_reward_scale=args.distance_reward_scale, collision_penalty=args.collision_penalty))
        self.args, self.rng, self.fraction_done = args, rng, fraction_done
        self.planner = PlannerExpert()
        if args.path_state:
            self.observation_space = gym.spaces.Box(-STATE_BOUND, STATE_BOUND, (STATE_DIM + PATH_STATE_DIM,), np.float32)

    def observe(self, obs, info):
        """The environment's state, followed by path_features where args.path_state."""
        if not self.args.path_state:
            return obs
        return np.concatenate([obs, path_features(self.planner, info["pose"], info["goal"])])

    def reset(self, *, seed=None, options=None):
        args, rng = self.args, self.rng
        mode = "circle" if rng.random() < args.moving_goal_fraction else "static"
        obs, info = self.env.reset(seed=int(rng.integers(2 ** 31)), options={
            "goal_mode": mode, "density": curriculum_density(self.fraction_done(), args, rng)})
        if args.progress_distance == "geodesic" or args.path_state:
            self.planner.reset(self.env.unwrapped.layout)
        self.previous = self.goal_distance(info)
        return self.observe(obs, info), info

    def goal_distance(self, info) -> np.ndarray:
        """(euclidean, geodesic) distance to the goal, for the progress reward."""
        geodesic = self.planner.geodesic_distance(info["pose"][:2], info["goal"]) \
            if self.args.progress_distance == "geodesic" else float("inf")
        return np.array([info["goal_distance"], geodesic])

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        env = self.env.unwrapped
        clearance = min(obstacle_clearance(env.pose[None, :2], env.layout)[0],
                        wall_clearance(env.pose[None, :2])[0]) - env.robot_radius
        distance = self.goal_distance(info)
        use = 1 if np.isfinite(distance[1]) and np.isfinite(self.previous[1]) else 0  # geodesic where both have one
        reward = shaped_reward(reward, self.previous[use] - distance[use], info, clearance, self.args)
        self.previous = distance
        return self.observe(obs, info), reward, terminated, truncated, info

    def planner_action(self) -> np.ndarray:
        env = self.env.unwrapped
        if getattr(self.planner, "layout", None) is not env.layout:  # Euclidean progress: planned on first use
            self.planner.reset(env.layout)
        return self.planner.act(None, env.pose, env.goal_position())
