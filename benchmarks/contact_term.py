"""How often a future drives into a neighbour's or foe's logged future (issue 26).

    python benchmarks/contact_term.py --data DIR [--checkpoint CKPT] [--exemplars N]
        [--margins M ...] [--seed N]

For a sample of the exemplars of a recording (``--exemplars``, drawn with ``--seed``): how many
of their shown neighbours and foes are exemplars themselves (the partners whose logged futures
are known, :func:`inttrajsim.dataset.partner_futures`), and the share of exemplars whose logged
future, and with ``--checkpoint`` whose most likely mode, brings the 5 m x 1.8 m footprint
within each margin of a partner's footprint along its logged future
(:func:`inttrajsim.open_loop.contact_depth`). docs/recipes.md, "A probe: a contact term".
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from inttrajsim.checkpoint import load_checkpoint
from inttrajsim.dataset import load_exemplars, partner_futures, partners_shown
from inttrajsim.open_loop import CONTACT_MARGIN_M, logged_contact


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, help="a recording folder")
    parser.add_argument("--checkpoint", help="also a model's most likely mode")
    parser.add_argument("--exemplars", type=int, default=200_000)
    parser.add_argument("--margins", type=float, nargs="+", default=[0.0, CONTACT_MARGIN_M, 0.5])
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    arrays = load_exemplars(args.data).arrays
    n = len(arrays["step"])
    rng = np.random.default_rng(args.seed)
    index = np.sort(rng.choice(n, min(args.exemplars, n), replace=False))
    partners = partner_futures(arrays)
    for margin in args.margins:
        depth = logged_contact(arrays, index=index, margin=margin, partners=partners)
        print(f"logged futures, margin {margin:g} m: {np.mean(depth > 0):.4%} of {len(index):,} "
              f"exemplars pay (mean {depth.mean():.5f}, max {depth.max():.3f})")
    print(f"partner slots shown {partners_shown(arrays).sum(0).tolist()}, known "
          f"{partners['partner_known'].sum(0).tolist()} (neighbours 1, 2, foes 1, 2; all "
          f"{n:,} exemplars)")
    if args.checkpoint:
        model, _ = load_checkpoint(args.checkpoint)
        depth = logged_contact(arrays, model, index, CONTACT_MARGIN_M, partners)
        print(f"{args.checkpoint}, most likely mode, margin {CONTACT_MARGIN_M:g} m: "
              f"{np.mean(depth > 0):.4%} of {len(index):,} exemplars pay (mean "
              f"{depth.mean():.5f}, max {depth.max():.3f})")


if __name__ == "__main__":
    main()
