"""PyTorch reference of one full learner update, for the agent's fixture test.

Reads agent/tests/fixtures/update_inputs.safetensors (written by
`cargo run --release -p agent --example export_update_fixture`: the initial
parameters of a small learner by name, a batch, expert frames and the config
as JSON metadata), recomputes the update's losses and gradients with
autograd from the same parameters, and writes
agent/tests/fixtures/update_torch.safetensors:

  critic_loss, policy_loss, d_loss (scalars as [1]), priorities [B],
  d_next [B, N] (D(s') of every next state), and grad.<param> for the
  online encoder and critic (critic loss), the policy (policy loss) and the
  discriminator (D loss).

The network layouts and the loss definitions are those documented in
agent/src/networks.rs and agent/src/learning.rs; this file restates them
functionally, straight from the parameter names.

    /root/.venv-torch/bin/python learner/pytorch/make_update_fixture.py
"""

import json
import os

import torch
import torch.nn.functional as F
from safetensors import safe_open
from safetensors.torch import save_file

ROOT = os.path.join(os.path.dirname(__file__), "..", "..", "agent", "tests", "fixtures")
torch.set_default_dtype(torch.float64)  # the reference in double precision


def load():
    path = os.path.join(ROOT, "update_inputs.safetensors")
    with safe_open(path, framework="pt") as f:
        cfg = json.loads(f.metadata()["config"])
        tensors = {k: f.get_tensor(k).double() for k in f.keys()}
    return cfg, tensors


def main():
    cfg, t = load()
    net, d, im = cfg["network"], cfg["d4pg"], cfg["imitation"]
    assert im["features"] == "value" and im["reward"] == "sparse-imitation" and im["discriminator_layers"] == 1
    P = {k: v.clone().requires_grad_(True) for k, v in t.items() if not (k.startswith("batch.") or k == "expert")}
    blocks = len(net["encoder_channels"])
    units = (net["convs_per_block"] - 1) // 2

    def frames(x):
        return x.permute(0, 3, 1, 2) / 255.0

    def conv_in_elu(x, prefix, i, stride):
        x = F.conv2d(x, P[f"{prefix}.conv{i}.weight"], P[f"{prefix}.conv{i}.bias"], stride=stride, padding=1)
        x = F.instance_norm(x, weight=P[f"{prefix}.norm{i}.weight"], bias=P[f"{prefix}.norm{i}.bias"], eps=1e-5)
        return F.elu(x)

    def encoder(name, x):
        for b in range(blocks):
            p = f"{name}.block{b}"
            x = conv_in_elu(x, p, 0, 2)
            for u in range(units):
                y = conv_in_elu(x, p, 1 + 2 * u, 1)
                y = conv_in_elu(y, p, 2 + 2 * u, 1)
                x = x + y
        x = x.flatten(1)
        x = F.linear(x, P[f"{name}.fc.weight"], P[f"{name}.fc.bias"])
        x = F.layer_norm(x, (x.shape[1],), P[f"{name}.fc_norm.weight"], P[f"{name}.fc_norm.bias"], eps=1e-5)
        return torch.tanh(x)

    def mlp(name, x, layers, tanh):
        for i in range(layers):
            x = F.linear(x, P[f"{name}.fc{i}.weight"], P[f"{name}.fc{i}.bias"])
            if i < layers - 1:
                x = F.elu(x)
        return torch.tanh(x) if tanh else x

    heads = len(net["head_hidden"]) + 1
    bsz, n = t["batch.steps"].shape[0], d["n_step"]
    steps = t["batch.steps"].long()
    atoms = d["atoms"]
    z = torch.linspace(d["v_min"], d["v_max"], atoms)
    gamma, alpha = d["discount"], im["alpha"]

    # 1. D(s') on every next state.
    with torch.no_grad():
        d_next = torch.stack([torch.sigmoid(mlp("discriminator", encoder("encoder", frames(t["batch.next_obs"][:, k])), 1, False)[:, 0])
                              for k in range(n)], 1)
        r = alpha * t["batch.sparse_rewards"] + (1 - alpha) * d_next
        valid = (torch.arange(n)[None, :] < steps[:, None]).double()
        returns = (r * valid * (gamma ** torch.arange(n, dtype=torch.float64))[None, :]).sum(1)
        # 2. Target distribution, projected (Bellemare et al. 2017).
        boot = t["batch.next_obs"][torch.arange(bsz), steps - 1]
        tf = encoder("target_encoder", frames(boot))
        probs = torch.softmax(mlp("target_critic", torch.cat([tf, mlp("target_policy", tf, heads, True)], 1), heads, False), 1)
        delta = (d["v_max"] - d["v_min"]) / (atoms - 1)
        shifted = (returns[:, None] + t["batch.bootstrap_discount"][:, None] * z[None, :]).clamp(d["v_min"], d["v_max"])
        pos = ((shifted - d["v_min"]) / delta).clamp(0, atoms - 1)
        lo, hi = pos.floor(), pos.ceil()
        same = (lo == hi).double()
        target = torch.zeros(bsz, atoms)
        target.scatter_add_(1, lo.long(), probs * (hi - pos + same))
        target.scatter_add_(1, hi.long(), probs * (pos - lo) * (1 - same))

    # 3. Policy loss through the critic head, features stop-gradient.
    feats = encoder("encoder", frames(t["batch.obs"]))
    fd = feats.detach()
    q = (torch.softmax(mlp("critic", torch.cat([fd, mlp("policy", fd, heads, True)], 1), heads, False), 1) * z).sum(1)
    policy_loss = -q.mean()
    # 4. Critic loss, importance weighted.
    logits = mlp("critic", torch.cat([feats, t["batch.actions"]], 1), heads, False)
    per_sample = -(target * F.log_softmax(logits, 1)).sum(1)
    critic_loss = (t["batch.importance_weights"] * per_sample).mean()
    # 5. D: replay states 0, expert frames 1.
    with torch.no_grad():
        ef = encoder("encoder", frames(t["expert"]))
    la = mlp("discriminator", fd, 1, False)[:, 0]
    le = mlp("discriminator", ef, 1, False)[:, 0]
    d_loss = F.binary_cross_entropy_with_logits(la, torch.zeros(bsz)) + F.binary_cross_entropy_with_logits(le, torch.ones(bsz))

    out = {
        "critic_loss": critic_loss.detach().reshape(1),
        "policy_loss": policy_loss.detach().reshape(1),
        "d_loss": d_loss.detach().reshape(1),
        "priorities": per_sample.detach(),
        "d_next": d_next,
    }
    for loss, prefixes in ((critic_loss, ("encoder.", "critic.")), (policy_loss, ("policy.",)), (d_loss, ("discriminator.",))):
        names = [k for k in P if k.startswith(prefixes)]
        grads = torch.autograd.grad(loss, [P[k] for k in names], retain_graph=True, allow_unused=True)
        for k, g in zip(names, grads):
            out[f"grad.{k}"] = torch.zeros_like(P[k]) if g is None else g
    out = {k: v.float().contiguous() for k, v in out.items()}
    path = os.path.join(ROOT, "update_torch.safetensors")
    save_file(out, path, metadata={"torch": torch.__version__})
    print(f"wrote {path}: critic_loss {out['critic_loss'].item():.6f} policy_loss {out['policy_loss'].item():.6f} "
          f"d_loss {out['d_loss'].item():.6f}")


if __name__ == "__main__":
    main()
