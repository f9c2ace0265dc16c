"""The task reader's adapter: low-rank updates of MiniLM's dense layers (LoRA, Hu et al. 2021).

A linear read-out of the pretrained sentence vector cannot undo what mean pooling mixes: "the
motion should be snappy" lies next to "the motion should be smooth". The adapter lets the
encoder itself learn the clause classes (``reader.CLAUSE_CLASSES``) from the clause corpus
(``corpus.clause_corpus``) and the one-clause hand-written texts: every dense layer of the
adapted transformer layers gets ``W + A @ B`` (A: in x rank, B: rank x out; B starts at zero,
so training starts from the pretrained encoder), trained with a 7-class linear head on the
unit-norm embedding. Only the factors ship (in ``reader.npz``, ``adapter/<tensor>.a`` and
``.b``); ``merge`` adds them to the NumPy encoder's weights at load, so reading stays
NumPy-only. Training needs torch (the ``rl`` extra). The choice of layers, rank and epochs was
made by left-one-set-out cross-validation (docs/advisor.md).
"""

from __future__ import annotations

import math
import time

import numpy as np

__all__ = ["ADAPTED", "EPOCHS", "HEAD_SCALE", "LAYERS", "PREFIX", "RANK", "factors_in", "merge",
           "train_adapter", "train_classifier"]

# the dense layers of a BERT layer the adapter updates
ADAPTED = ("attention.self.query", "attention.self.key", "attention.self.value",
           "attention.output.dense", "intermediate.dense", "output.dense")
LAYERS = 6  # the adapted layers, counted from the top (all six of MiniLM)
RANK = 8
EPOCHS = 3
PROGRESS_EVERY_S = 30.0  # a progress line at least this often while an epoch runs
PREFIX = "adapter/"
HEAD_SCALE = 10.0  # the linear head reads the unit-norm embedding times this (a cosine classifier)


def factors_in(weights: dict[str, np.ndarray], prefix: str = PREFIX) -> dict[str, np.ndarray]:
    """The factors stored under ``prefix`` among a reader's weights, by tensor name
    (``...query.a``)."""
    return {k.removeprefix(prefix): v for k, v in weights.items() if k.startswith(prefix)}


def merge(w: dict[str, np.ndarray], factors: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The encoder's tensors (dense weights as (in, out), ``llm/encoder.MiniLM``) with each
    adapted weight replaced by W + A @ B."""
    out = dict(w)
    for name in {k.rsplit(".", 1)[0] for k in factors}:
        key = f"{name}.weight"
        out[key] = (w[key] + factors[f"{name}.a"] @ factors[f"{name}.b"]).astype(np.float32)
    return out


def train_adapter(enc, texts: list[str], labels: list[int], n_classes: int, seed: int = 0,
                  layers: int = LAYERS, rank: int = RANK, epochs: int = EPOCHS,
                  lr: float = 1e-3, batch: int = 32, log=None) -> dict[str, np.ndarray]:
    """The adapter's factors (under ``PREFIX``) of :func:`train_classifier`, its head dropped."""
    return train_classifier(enc, texts, labels, n_classes, seed, layers, rank, epochs, lr,
                            batch, log=log)[0]


def train_classifier(enc, texts: list[str], labels: list[int], n_classes: int, seed: int = 0,
                     layers: int = LAYERS, rank: int = RANK, epochs: int = EPOCHS,
                     lr: float = 1e-3, batch: int = 32, prefix: str = PREFIX, log=None
                     ) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """(factors named ``prefix + tensor``, head W (classes, 384), head b) for the encoder
    ``enc`` (an ``encoder.MiniLM``), trained with a linear head on (text, class) pairs: a torch
    forward pass identical to the NumPy one (a test compares the two), AdamW, the head at a
    learning rate of 1e-2 on the embedding scaled by ``HEAD_SCALE`` (a cosine classifier).
    ``log``: a line after each epoch (its loss and the time so far)."""
    import torch

    torch.manual_seed(seed)
    base = {k: torch.from_numpy(np.array(v, dtype=np.float32)) for k, v in enc.w.items()}
    top = range(enc.layers - layers, enc.layers)
    names = [f"encoder.layer.{i}.{m}" for i in top for m in ADAPTED]
    params = {}
    for name in names:
        fan_in, fan_out = base[f"{name}.weight"].shape
        params[f"{name}.a"] = torch.nn.Parameter(torch.randn(fan_in, rank) / math.sqrt(fan_in))
        params[f"{name}.b"] = torch.nn.Parameter(torch.zeros(rank, fan_out))
    head = torch.nn.Linear(base["embeddings.LayerNorm.weight"].shape[0], n_classes)
    optimiser = torch.optim.AdamW([{"params": list(params.values()), "lr": lr,
                                    "weight_decay": 0.0},
                                   {"params": head.parameters(), "lr": 1e-2}])
    y = torch.tensor(labels)
    started = reported = time.perf_counter()
    for epoch in range(1, epochs + 1):
        order, total = torch.randperm(len(texts)), 0.0
        for start in range(0, len(texts), batch):
            idx = order[start : start + batch]
            z = torch_embed(enc, base, params, [texts[i] for i in idx])
            loss = torch.nn.functional.cross_entropy(head(HEAD_SCALE * z), y[idx])
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            total += float(loss.detach()) * len(idx)
            now = time.perf_counter()
            if log is not None and now - reported >= PROGRESS_EVERY_S:  # no silent minutes
                reported, done = now, (epoch - 1) * len(texts) + start + len(idx)
                eta = (now - started) / done * (epochs * len(texts) - done)
                log(f"epoch {epoch}/{epochs}: {start + len(idx)}/{len(texts)} texts "
                    f"({now - started:.0f} s, ETA {eta:.0f} s)")
        if log is not None:
            elapsed = time.perf_counter() - started
            log(f"epoch {epoch}/{epochs} on {len(texts)} texts: loss {total / len(texts):.3f} "
                f"({elapsed:.0f} s, ETA {elapsed / epoch * (epochs - epoch):.0f} s)")
    factors = {f"{prefix}{k}": v.detach().numpy().astype(np.float32) for k, v in params.items()}
    return (factors, head.weight.detach().numpy().astype(np.float32),
            head.bias.detach().numpy().astype(np.float32))


def torch_embed(enc, base: dict, params: dict, texts: list[str]):
    """Unit-norm embeddings in torch: ``encoder.MiniLM._batch`` with W + A @ B where the
    factors are given."""
    import torch

    encodings = enc.tokenizer.encode_batch(texts)
    ids = torch.tensor([e.ids for e in encodings])
    mask = torch.tensor([e.attention_mask for e in encodings], dtype=torch.float32)
    types = torch.tensor([e.type_ids for e in encodings])
    eps = enc.eps

    def norm(x, p):
        return torch.nn.functional.layer_norm(x, x.shape[-1:], base[f"{p}.weight"],
                                              base[f"{p}.bias"], eps)

    def linear(x, name):
        w = base[f"{name}.weight"]
        if f"{name}.a" in params:
            w = w + params[f"{name}.a"] @ params[f"{name}.b"]
        return x @ w + base[f"{name}.bias"]

    h = (base["embeddings.word_embeddings.weight"][ids]
         + base["embeddings.position_embeddings.weight"][: ids.shape[1]]
         + base["embeddings.token_type_embeddings.weight"][types])
    h = norm(h, "embeddings.LayerNorm")
    bias = ((1.0 - mask) * torch.finfo(torch.float32).min)[:, None, None, :]
    n, t, d = h.shape
    heads = enc.heads
    for i in range(enc.layers):
        p = f"encoder.layer.{i}"
        q, k, v = (linear(h, f"{p}.attention.self.{m}").reshape(n, t, heads, d // heads)
                   .transpose(1, 2) for m in ("query", "key", "value"))
        scores = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(d // heads) + bias, -1)
        context = (scores @ v).transpose(1, 2).reshape(n, t, d)
        h = norm(h + linear(context, f"{p}.attention.output.dense"),
                 f"{p}.attention.output.LayerNorm")
        inner = torch.nn.functional.gelu(linear(h, f"{p}.intermediate.dense"))
        h = norm(h + linear(inner, f"{p}.output.dense"), f"{p}.output.LayerNorm")
    pooled = (h * mask[..., None]).sum(1) / mask.sum(1, keepdim=True).clamp_min(1e-9)
    return torch.nn.functional.normalize(pooled, dim=-1)
