"""Is the recurrent update's unroll the lever (issue 25)? saavn's ``RecurrentCore`` (one ``nn.GRU`` call per stretch
between the steps where any env starts an episode, habitat's unroll) against every env's episodes as independent
sequences in **one** packed ``nn.GRU`` call (``pack_padded_sequence``), forward + backward over one PPO minibatch
(T = 64 steps × 8 envs, the tiny preset's sizes), at two episode lengths. Prints both medians, their ratio and the
largest difference of the outputs (the two are the same function).

    python bench/gru_unroll.py [--repeats 40] [--threads 1]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch
from torch.nn.utils.rnn import pack_padded_sequence, pad_packed_sequence

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.machine_info import describe  # noqa: E402
from saavn_common.rl.networks import RecurrentCore  # noqa: E402


def packed_unroll(core: RecurrentCore, x: torch.Tensor, h0: torch.Tensor, masks: torch.Tensor):
    """The same function as ``core(x, h0, masks)``: each env's steps cut at its own episode starts, all segments
    padded into one packed sequence batch, one GRU call, scattered back to (T, B, H)."""
    T, B = masks.shape
    starts = masks == 0
    starts[0] = True
    bt = starts.t().nonzero()  # (segments, 2): env, start step; sorted by env, then step
    b_idx, t_idx = bt[:, 0], bt[:, 1]
    same_env_next = torch.zeros_like(b_idx, dtype=torch.bool)
    same_env_next[:-1] = b_idx[1:] == b_idx[:-1]
    end = torch.full_like(t_idx, T)
    end[:-1] = torch.where(same_env_next[:-1], t_idx[1:], end[:-1])
    lengths = end - t_idx
    k = torch.arange(int(lengths.max())).unsqueeze(1)
    tt = (t_idx.unsqueeze(0) + k).clamp(max=T - 1)
    bb = b_idx.unsqueeze(0).expand_as(tt)
    h_init = (h0[b_idx] * masks[t_idx, b_idx].unsqueeze(-1)).unsqueeze(0)
    out_p, h_n = core.gru(pack_padded_sequence(x[tt, bb], lengths, enforce_sorted=False), h_init)
    out_pad, _ = pad_packed_sequence(out_p, total_length=tt.shape[0])
    valid = k < lengths.unsqueeze(0)
    out = out_pad.new_zeros(T, B, out_pad.shape[-1]).index_put((tt[valid], bb[valid]), out_pad[valid])
    return out, h_n[0][~same_env_next]  # each env's last segment holds its final state


def timed(f, x: torch.Tensor, h0: torch.Tensor, masks: torch.Tensor) -> float:
    x = x.clone().requires_grad_(True)
    t = time.perf_counter()
    out, h = f(x, h0, masks)
    (out.square().sum() + h.sum()).backward()
    return time.perf_counter() - t


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=40)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    T, B, D, H = 64, 8, 128, 64  # tiny: 64 visual + 64 audio features (concat) into a GRU of 64
    core = RecurrentCore(D, H)
    print(describe())
    for ep_len in (15, 40):
        x, h0 = torch.randn(T, B, D), torch.randn(B, H)
        masks = (torch.rand(T, B) > 1.0 / ep_len).float()
        with torch.no_grad():
            (o1, h1), (o2, h2) = core(x, h0, masks), packed_unroll(core, x, h0, masks)
        diff = max(float((o1 - o2).abs().max()), float((h1 - h2).abs().max()))
        seg, pk = [], []
        for _ in range(args.repeats):  # interleaved: load drifts hit both alike
            seg.append(timed(core.forward, x, h0, masks))
            pk.append(timed(lambda *a: packed_unroll(core, *a), x, h0, masks))
        a, b = statistics.median(seg), statistics.median(pk)
        calls = int((masks[1:] == 0).any(dim=1).sum()) + 1
        print(f"mean episode {ep_len} steps: segmented ({calls} GRU calls) {a * 1e3:.1f} ms, packed (1 call) "
              f"{b * 1e3:.1f} ms; segmented / packed {a / b:.2f}; max |difference| {diff:.1e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
