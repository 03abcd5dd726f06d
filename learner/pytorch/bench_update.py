"""PyTorch twin of `learner bench`: the identical networks, losses and batch
of one full learner update (critic + policy + D, and D_goal for the
goal-imitation reward), timed on the CPU with the same thread count.

    python learner/pytorch/bench_update.py --config configs/cpu.toml [--batch-size N] [--iters N] [--threads N]

Ends with one JSON line {"profile", "pytorch_update_ms", ...}. The layout of
every network and the order of the update follow agent/src/networks.rs and
agent/src/learning.rs:

- encoder: per block, conv(stride 2) -> InstanceNorm(affine) -> ELU, then
  (convs_per_block - 1) / 2 residual units x + [conv IN ELU conv IN ELU](x);
  Flatten -> Linear -> LayerNorm -> tanh
- critic: MLP([features, action] -> hidden -> atoms), ELU between layers
- policy: MLP(features (stop-gradient) -> hidden -> action_dim) -> tanh
- D: Linear(features -> 1) (more layers for discriminator_layers > 1)
- update: D(s') on the N next frames of every sequence; the target
  distribution from the target networks on s_{t+steps}, projected onto the
  support (Bellemare et al. 2017); the policy loss -mean Q(s, pi(s)); the
  importance-weighted critic cross-entropy; D's loss on replay states (label
  0) and expert frames (label 1); critic global-norm clip; Adam steps.
"""

import argparse
import json
import os
import statistics
import time
import tomllib

import torch
import torch.nn as tnn
import torch.nn.functional as F

DEFAULTS = {
    "env": {"task": "stack", "image_size": 64},
    "network": {"encoder_channels": [16, 32, 32], "convs_per_block": 3, "feature_dim": 256, "head_hidden": [256, 256]},
    "d4pg": {"v_min": 0.0, "v_max": 100.0, "atoms": 101, "n_step": 5, "discount": 0.99, "actor_lr": 1e-4,
             "critic_lr": 1e-4, "batch_size": 64, "critic_clip_norm": 40.0},
    "imitation": {"reward": "sparse-imitation", "features": "value", "alpha": 0.5, "discriminator_lr": 1e-3,
                  "discriminator_layers": 1, "discriminator_hidden": 128},
    "learner": {"threads": 1},
}


def load_config(path):
    cfg = {k: dict(v) for k, v in DEFAULTS.items()}
    if path:
        with open(path, "rb") as f:
            data = tomllib.load(f)
        for section, values in data.items():
            if section in cfg:
                cfg[section].update(values)
    return cfg


class Residual(tnn.Module):
    def __init__(self, inner):
        super().__init__()
        self.inner = inner

    def forward(self, x):
        return x + self.inner(x)


def encoder(net, image_size):
    layers, in_ch = [], 3
    for ch in net["encoder_channels"]:
        layers += [tnn.Conv2d(in_ch, ch, 3, 2, 1), tnn.InstanceNorm2d(ch, affine=True), tnn.ELU()]
        for _ in range((net["convs_per_block"] - 1) // 2):
            layers.append(Residual(tnn.Sequential(
                tnn.Conv2d(ch, ch, 3, 1, 1), tnn.InstanceNorm2d(ch, affine=True), tnn.ELU(),
                tnn.Conv2d(ch, ch, 3, 1, 1), tnn.InstanceNorm2d(ch, affine=True), tnn.ELU())))
        in_ch = ch
    side = image_size >> len(net["encoder_channels"])
    layers += [tnn.Flatten(), tnn.Linear(in_ch * side * side, net["feature_dim"]),
               tnn.LayerNorm(net["feature_dim"]), tnn.Tanh()]
    return tnn.Sequential(*layers)


def mlp(inp, hidden, out, tanh):
    layers, width = [], inp
    for h in hidden:
        layers += [tnn.Linear(width, h), tnn.ELU()]
        width = h
    layers.append(tnn.Linear(width, out))
    if tanh:
        layers.append(tnn.Tanh())
    return tnn.Sequential(*layers)


def frames_to_tensor(frames):
    # [B, S, S, 3] uint8 -> [B, 3, S, S] float in [0, 1]
    return frames.permute(0, 3, 1, 2).contiguous().float().mul_(1.0 / 255.0)


def project(probs, returns, discounts, z, v_min, v_max):
    """Categorical projection of probs on atoms returns + discounts * z onto z."""
    atoms = z.numel()
    delta = (v_max - v_min) / (atoms - 1)
    shifted = (returns[:, None] + discounts[:, None] * z[None, :]).clamp(v_min, v_max)
    b = ((shifted - v_min) / delta).clamp(0, atoms - 1)
    lower, upper = b.floor(), b.ceil()
    same = (upper == lower).float()
    out = torch.zeros_like(probs)
    out.scatter_add_(1, lower.long(), probs * (upper - b + same))
    out.scatter_add_(1, upper.long(), probs * (b - lower) * (1 - same))
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config")
    ap.add_argument("--batch-size", type=int)
    ap.add_argument("--iters", type=int)
    ap.add_argument("--threads", type=int)
    ap.add_argument("--bf16", action="store_true",
                    help='run the update under torch.autocast("cpu", dtype=torch.bfloat16)')
    args = ap.parse_args()
    cfg = load_config(args.config)
    net, d, im = cfg["network"], cfg["d4pg"], cfg["imitation"]
    b = args.batch_size or d["batch_size"]
    threads = args.threads or cfg["learner"]["threads"]
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    size = cfg["env"]["image_size"]
    n = d["n_step"]
    a_dim = 9 if cfg["env"]["task"] == "stack" else 6
    f_dim = net["feature_dim"]
    atoms = d["atoms"]
    gamma = d["discount"]
    reward = im["reward"]
    use_d = reward in ("sparse-imitation", "goal-imitation", "imitation")
    use_goal = reward == "goal-imitation"
    if im["features"] != "value":
        raise SystemExit("bench_update.py implements value features (the profiles' default) only")

    enc = encoder(net, size)
    critic = mlp(f_dim + a_dim, net["head_hidden"], atoms, False)
    policy = mlp(f_dim, net["head_hidden"], a_dim, True)
    t_enc, t_critic, t_policy = encoder(net, size), mlp(f_dim + a_dim, net["head_hidden"], atoms, False), \
        mlp(f_dim, net["head_hidden"], a_dim, True)
    t_enc.load_state_dict(enc.state_dict())
    t_critic.load_state_dict(critic.state_dict())
    t_policy.load_state_dict(policy.state_dict())
    disc_hidden = [im["discriminator_hidden"]] * (im["discriminator_layers"] - 1)
    disc = mlp(f_dim, disc_hidden, 1, False)
    goal_disc = mlp(f_dim, disc_hidden, 1, False)
    critic_params = list(enc.parameters()) + list(critic.parameters())
    critic_opt = torch.optim.Adam(critic_params, lr=d["critic_lr"])
    policy_opt = torch.optim.Adam(policy.parameters(), lr=d["actor_lr"])
    disc_opt = torch.optim.Adam(list(disc.parameters()) + list(goal_disc.parameters()), lr=im["discriminator_lr"])
    z = torch.linspace(d["v_min"], d["v_max"], atoms)
    alpha = im["alpha"]

    g = torch.Generator().manual_seed(1)
    obs = torch.randint(0, 256, (b, size, size, 3), dtype=torch.uint8, generator=g)
    next_obs = torch.randint(0, 256, (b, n, size, size, 3), dtype=torch.uint8, generator=g)
    expert = torch.randint(0, 256, (b, size, size, 3), dtype=torch.uint8, generator=g)
    goal = torch.randint(0, 256, (b, size, size, 3), dtype=torch.uint8, generator=g)
    actions = torch.rand(b, a_dim, generator=g) * 2 - 1
    sparse = (torch.rand(b, n, generator=g) < 0.1).float()
    dense = torch.rand(b, n, generator=g) * 1.25
    steps = torch.full((b,), n, dtype=torch.long)
    boot_discount = torch.full((b,), gamma ** n)
    weights = torch.rand(b, generator=g) * 0.8 + 0.2
    gammas = gamma ** torch.arange(n, dtype=torch.float32)

    def update():
        # 1. D(s') (and D_goal(s')) on the next states, step by step.
        with torch.no_grad():
            d_next = torch.zeros(b, n)
            goal_next = torch.zeros(b, n)
            if use_d:
                for k in range(n):
                    feats = enc(frames_to_tensor(next_obs[:, k]))
                    d_next[:, k] = torch.sigmoid(disc(feats)[:, 0].float())
                    if use_goal:
                        goal_next[:, k] = torch.sigmoid(goal_disc(feats)[:, 0].float())
            if reward == "dense":
                r = dense
            elif reward == "sparse":
                r = sparse
            elif reward == "sparse-imitation":
                r = alpha * sparse + (1 - alpha) * d_next
            elif reward == "goal-imitation":
                r = alpha * goal_next + (1 - alpha) * d_next
            else:
                r = d_next
            valid = (torch.arange(n)[None, :] < steps[:, None]).float()
            returns = (r * valid * gammas[None, :]).sum(1)
            # 2. The projected target distribution.
            boot = next_obs[torch.arange(b), steps - 1]
            tf = t_enc(frames_to_tensor(boot))
            t_logits = t_critic(torch.cat([tf, t_policy(tf)], 1))
            target = project(torch.softmax(t_logits.float(), 1), returns, boot_discount, z, d["v_min"], d["v_max"])
            expert_feats = enc(frames_to_tensor(expert)) if use_d else None
            goal_feats = enc(frames_to_tensor(goal)) if use_goal else None
        # 3. Torso on s_t, policy loss (gradient into the policy only).
        feats = enc(frames_to_tensor(obs))
        fd = feats.detach()
        q = (torch.softmax(critic(torch.cat([fd, policy(fd)], 1)).float(), 1) * z).sum(1)
        policy_loss = -q.mean()
        policy_grads = torch.autograd.grad(policy_loss, list(policy.parameters()))
        # 4. Critic loss.
        logits = critic(torch.cat([feats, actions], 1))
        per_sample = -(target * F.log_softmax(logits.float(), 1)).sum(1)
        critic_loss = (weights * per_sample).mean()
        # 5. D (and D_goal).
        # (none when the reward uses no discriminator, as in ours)
        d_loss = torch.zeros(())
        if use_d:
            la, le = disc(fd)[:, 0].float(), disc(expert_feats)[:, 0].float()
            d_loss = F.binary_cross_entropy_with_logits(la, torch.zeros(b)) + \
                F.binary_cross_entropy_with_logits(le, torch.ones(b))
        if use_goal:
            ga, ge = goal_disc(fd)[:, 0].float(), goal_disc(goal_feats)[:, 0].float()
            d_loss = d_loss + F.binary_cross_entropy_with_logits(ga, torch.zeros(b)) + \
                F.binary_cross_entropy_with_logits(ge, torch.ones(b))
        critic_opt.zero_grad(set_to_none=False)
        disc_opt.zero_grad(set_to_none=False)
        (critic_loss + d_loss).backward()
        for p, gr in zip(policy.parameters(), policy_grads):
            p.grad = gr
        # 6. Checks, clipping, steps.
        for name, v in (("critic_loss", critic_loss), ("policy_loss", policy_loss), ("d_loss", d_loss)):
            if not torch.isfinite(v):
                raise SystemExit(f"{name} is not finite")
        torch.nn.utils.clip_grad_norm_(critic_params, d["critic_clip_norm"])
        critic_opt.step()
        policy_opt.step()
        disc_opt.step()
        return float(critic_loss.detach())

    plain_update = update

    def update():
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=args.bf16):
            return plain_update()

    t0 = time.perf_counter()
    update()
    warm_ms = (time.perf_counter() - t0) * 1e3
    iters = args.iters or max(3, min(20, int(10_000 / max(warm_ms, 1.0))))
    times = []
    for _ in range(iters):
        t = time.perf_counter()
        loss = update()
        times.append((time.perf_counter() - t) * 1e3)
    profile = os.path.splitext(os.path.basename(args.config))[0] if args.config else "default"
    print(json.dumps({
        "profile": profile, "batch_size": b, "image_size": size, "threads": threads,
        "torch": torch.__version__, "precision": "bf16-autocast" if args.bf16 else "f32",
        "pytorch_update_ms": statistics.median(times),
        "pytorch_update_ms_min": min(times), "updates": iters, "last_critic_loss": loss,
    }))


if __name__ == "__main__":
    main()
