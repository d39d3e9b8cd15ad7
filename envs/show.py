"""Contact sheet of a task's cameras at reset: `python -m envs.show --task NAME --out task.png [--size 224]`."""

import argparse
import os

import cv2
import jax
import numpy as np

import envs


def contact_sheet(images: dict, *, label_height: int = 24) -> np.ndarray:
    """All camera images (name -> uint8[H, W, 3]) side by side, each with its name above; RGB uint8."""
    tiles = []
    for name, img in images.items():
        img = np.asarray(img, np.uint8)
        label = np.full((label_height, img.shape[1], 3), 255, np.uint8)
        scale = label_height / 40
        cv2.putText(label, name, (4, int(label_height * 0.75)), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1,
                    cv2.LINE_AA)
        tiles.append(np.concatenate([label, img], 0))
    gap = np.full((tiles[0].shape[0], 4, 3), 255, np.uint8)
    return np.concatenate(sum([[t, gap] for t in tiles], [])[:-1], 1)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--task", required=True, choices=envs.TASKS)
    parser.add_argument("--out", required=True, help="PNG path to write")
    parser.add_argument("--size", type=int, default=224, help="square image size per camera")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    env = envs.make(args.task, image_size=(args.size, args.size))
    state = jax.jit(env.reset)(jax.random.key(args.seed))
    sheet = contact_sheet({cam: state.obs["images"][cam] for cam in env.cameras})
    out = os.path.abspath(args.out)
    os.makedirs(os.path.dirname(out), exist_ok=True)
    tmp = out + ".tmp.png"
    if not cv2.imwrite(tmp, sheet[..., ::-1]):
        raise OSError(f"OpenCV could not write {tmp}")
    os.replace(tmp, out)
    print(f"wrote {out} ({', '.join(env.cameras)}, {args.size}x{args.size})")


if __name__ == "__main__":
    main()
