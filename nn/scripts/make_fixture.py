"""Writes nn/tests/fixtures/torch_fixture.safetensors: PyTorch's forward and
backward on a tiny network with every layer kind of the nn crate.

The network (names are the Rust parameter names):

    x [2, 3, 6, 6]
    stem      Conv2d 3->4, 3x3, stride 1, pad 1
    stem_norm InstanceNorm2d(4, affine) ; ELU
    block     x + conv2(ELU(norm1(conv1(x))))   (Conv2d 4->4 stride 1, InstanceNorm2d)
    down      Conv2d 4->4, stride 2 -> [2, 4, 3, 3] ; flatten -> [2, 36]
    fc        Linear 36->8 ; ln LayerNorm(8) ; tanh          -> h [2, 8]
    head      Linear 8->5 -> logits; softmax cross-entropy against target probs
    disc      Linear 8->1 -> d; BCE-with-logits against labels; sigmoid(d)

    loss = mean(cross-entropy rows) + BCE mean + 0.1 * sum(sigmoid(d))

Every weight and input comes from numpy's default_rng(1234), so the file is
reproducible. Stored: each parameter under its name, "grad/<name>" its
gradient, "input/*", "output/*". Run with a Python that has torch, numpy and
safetensors:  python nn/scripts/make_fixture.py
"""

import os

import numpy as np
import torch
from safetensors.numpy import save_file

torch.use_deterministic_algorithms(True)
rng = np.random.default_rng(1234)


def uniform(*shape, scale=0.5):
    return rng.uniform(-scale, scale, size=shape).astype(np.float32)


convs = {
    "stem": torch.nn.Conv2d(3, 4, 3, stride=1, padding=1),
    "block.conv1": torch.nn.Conv2d(4, 4, 3, stride=1, padding=1),
    "block.conv2": torch.nn.Conv2d(4, 4, 3, stride=1, padding=1),
    "down": torch.nn.Conv2d(4, 4, 3, stride=2, padding=1),
}
norms = {
    "stem_norm": torch.nn.InstanceNorm2d(4, affine=True),
    "block.norm1": torch.nn.InstanceNorm2d(4, affine=True),
}
linears = {
    "fc": torch.nn.Linear(36, 8),
    "head": torch.nn.Linear(8, 5),
    "disc": torch.nn.Linear(8, 1),
}
ln = torch.nn.LayerNorm(8)
modules = {**convs, **norms, **linears, "ln": ln}

with torch.no_grad():
    for name, m in modules.items():
        m.weight.copy_(torch.from_numpy(uniform(*m.weight.shape)))
        m.bias.copy_(torch.from_numpy(uniform(*m.bias.shape, scale=0.2)))
        if isinstance(m, (torch.nn.InstanceNorm2d, torch.nn.LayerNorm)):
            m.weight.add_(1.0)

x = torch.from_numpy(uniform(2, 3, 6, 6, scale=1.0)).requires_grad_(True)
target = rng.uniform(0.0, 1.0, size=(2, 5)).astype(np.float32)
target /= target.sum(axis=1, keepdims=True)
target_t = torch.from_numpy(target)
labels = np.array([[1.0], [0.0]], dtype=np.float32)
labels_t = torch.from_numpy(labels)

elu = torch.nn.functional.elu
a = elu(norms["stem_norm"](convs["stem"](x)))
b = a + convs["block.conv2"](elu(norms["block.norm1"](convs["block.conv1"](a))))
c = convs["down"](b).flatten(1)
h = torch.tanh(ln(linears["fc"](c)))
logits = linears["head"](h)
ce_rows = -(target_t * torch.log_softmax(logits, dim=1)).sum(dim=1)
d = linears["disc"](h)
bce = torch.nn.functional.binary_cross_entropy_with_logits(d, labels_t)
sig = torch.sigmoid(d)
loss = ce_rows.mean() + bce + 0.1 * sig.sum()
for t in (a, b, h, logits, d):
    t.retain_grad()
loss.backward()

out = {
    "input/x": x.detach().numpy(),
    "input/target": target,
    "input/labels": labels,
    "output/a": a.detach().numpy(),
    "output/b": b.detach().numpy(),
    "output/h": h.detach().numpy(),
    "output/logits": logits.detach().numpy(),
    "output/ce_rows": ce_rows.detach().numpy(),
    "output/d": d.detach().numpy(),
    "output/bce": bce.detach().numpy().reshape(1),
    "output/sigmoid": sig.detach().numpy(),
    "output/loss": loss.detach().numpy().reshape(1),
    "grad/x": x.grad.numpy(),
    "grad/h": h.grad.numpy(),
    "grad/logits": logits.grad.numpy(),
}
for name, m in modules.items():
    out[f"{name}.weight"] = m.weight.detach().numpy()
    out[f"{name}.bias"] = m.bias.detach().numpy()
    out[f"grad/{name}.weight"] = m.weight.grad.numpy()
    out[f"grad/{name}.bias"] = m.bias.grad.numpy()

path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests", "fixtures", "torch_fixture.safetensors")
os.makedirs(os.path.dirname(path), exist_ok=True)
save_file({k: np.ascontiguousarray(v, dtype=np.float32) for k, v in out.items()}, path, metadata={"torch": torch.__version__})
print(f"wrote {os.path.normpath(path)} ({len(out)} tensors, torch {torch.__version__}, loss {loss.item():.6f})")
