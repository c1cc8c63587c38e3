"""The VLA's view of a prompted frame: a correction frame of a D_corr folder with its arrow drawn (as the
training loader draws it), at the recorded size and at the policy's input size (resized as the processor
does), side by side, so one can check that the arrow stays legible at that size.

    python benchmarks/prompted_frame_at_policy_size.py --data D_CORR --size 96 --out docs/vla/prompted_96px.png
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, type=Path, help="a dataset folder with prompted (correction) episodes")
    p.add_argument("--size", type=int, default=96, help="the policy's input side (model.image_size)")
    p.add_argument("--frames", type=int, default=3, help="prompted frames to show")
    p.add_argument("--out", required=True, type=Path)
    args = p.parse_args()

    import cv2

    from topovla_ms.data.loader import iter_frames
    from topovla_ms.learners.vla.processor import resize_images
    from topovla_ms.prompts import draw_prompts

    picked = [f for f in iter_frames(args.data, success_only=False) if len(f.waypoints)]
    if not picked:
        raise SystemExit(f"{args.data}: no prompted frame")
    picked = [picked[i] for i in np.linspace(0, len(picked) - 1, args.frames).round().astype(int)]
    rows = []
    for f in picked:
        img = torch.from_numpy(f.image)[None]
        wp = torch.from_numpy(f.waypoints)[None].float()
        drawn = torch.as_tensor(draw_prompts(img, wp, torch.tensor([len(f.waypoints)]), torch.tensor([f.prompt_kind])))
        small = (resize_images(drawn, args.size)[0].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
        h = drawn.shape[1]
        up = cv2.resize(small, (h, h), interpolation=cv2.INTER_NEAREST)  # the policy's pixels, enlarged
        rows.append(np.concatenate([drawn[0].numpy(), np.full((h, 4, 3), 255, np.uint8), up], 1))
    sheet = np.concatenate([np.concatenate([r, np.full((4, r.shape[1], 3), 255, np.uint8)], 0) for r in rows], 0)
    sheet = cv2.resize(sheet, (sheet.shape[1] * 2, sheet.shape[0] * 2), interpolation=cv2.INTER_NEAREST)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    print(f"wrote {args.out}: left recorded ({picked[0].image.shape[0]} px), right at {args.size} px")


if __name__ == "__main__":
    main()
