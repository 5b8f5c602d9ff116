"""The network audit's weight swap at every cut: one chain per cut (private layers [k, cut),
public [cut, end)) against :func:`toolkit.audit.network.swap_every_cut`, which runs the private
layers once and only each cut's public tail. Same outputs (tests/test_audit.py checks them).

    .venv/bin/python bench/swap_cuts.py [--repeat 1]

The shipped base as the public network and a random-init private one at the default split, one
block from zero state, one torch thread; best of ``--repeat``, both measured in this process.
"""

from __future__ import annotations

import argparse

import torch
from _timing import best_of, cpu

from toolkit.audit.network import run_chain, swap_every_cut
from toolkit.choices import DEFAULT_SPLIT
from toolkit.models.checkpoint import load_checkpoint
from toolkit.models.e2vid import E2VIDRecurrent
from toolkit.models.split import layers, make_split, run_layers


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(1)
    print(f"CPU: {cpu()}; one torch thread")
    public = load_checkpoint("models/base-small.safetensors")[0].eval()
    torch.manual_seed(0)
    private = E2VIDRecurrent(public.cfg).eval()
    k, m_end = make_split(public, *DEFAULT_SPLIT).bounds("middle")
    n = len(layers(public))
    for h, w, t in ((48, 64, 4), (184, 240, 10)):  # the audit test's blocks; a 240x180 sensor's
        vox = torch.randn(t, 1, public.cfg.num_bins, h, w)
        with torch.no_grad():
            st: dict[int, tuple[torch.Tensor, ...]] = {}
            acts = torch.stack([run_layers(private, 0, k, vox[j], st, {}) for j in range(t)])

            def per_cut(acts: torch.Tensor = acts) -> object:
                return {c: run_chain([(private, k, c), (public, c, n)] if c > k else [(public, k, n)], acts)
                        for c in range(k, m_end + 1)}

            def shared(acts: torch.Tensor = acts) -> object:
                return swap_every_cut(private, public, k, m_end, acts)

            a, b = best_of(per_cut, args.repeat), best_of(shared, args.repeat)
        print(f"{w}x{h}, {t} windows, {m_end - k + 1} cuts: one chain per cut {a * 1e3:.0f} ms, "
              f"shared private layers {b * 1e3:.0f} ms ({a / b:.2f}x)")


if __name__ == "__main__":
    main()
