"""Command line: ``python -m ditjax.data inspect DIR``, ``python -m ditjax.data import-ros2 BAG ... --out DIR`` and
``python -m ditjax.data import-act EPISODES ... --out DIR`` (ACT / ALOHA HDF5)."""

from __future__ import annotations

import argparse
import collections
import pathlib
import sys

from ditjax.data.episode import EpisodeError, episode_path, episode_paths, read_episode, read_episode_info, write_episode
from ditjax.data.act_hdf5 import ACT_FPS, act_episode_files, read_act_episode
from ditjax.data.ros2 import TopicMap, import_bag


def inspect(data_dir, *, check: bool = False, out=None) -> int:
    """Prints one line per episode (steps, topics, instruction) and a summary; -> number of bad files."""
    out = sys.stdout if out is None else out
    paths = episode_paths(data_dir)
    print(f"{data_dir}: {len(paths)} episode file(s)", file=out)
    bad, steps, successes, instructions = 0, 0, [], collections.Counter()
    for p in paths:
        try:
            info = read_episode_info(p)
            if check:
                read_episode(p)  # decodes every message, so corrupt JPEGs and wrong counts show up too
        except EpisodeError as e:
            bad += 1
            print(f"  {p.name}  BAD: {e}", file=out)
            continue
        steps += info.num_steps
        successes.append(info.success)
        instructions[info.instruction] += 1
        cams = ", ".join(f"{c} {h}x{w}" for c, (h, w) in info.image_shapes.items()) or "none"
        print(f"  {p.name}  task={info.task} robot={info.robot} steps={info.num_steps} "
              f"({info.num_steps / info.fps:.1f}s at {info.fps:g} fps) success={info.success:g} "
              f"proprio={info.proprio_dim} action={info.action_dim} cameras=[{cams}] {info.image_codec}", file=out)
        print(f"    instruction: {info.instruction!r}", file=out)
        print("    topics: " + ", ".join(f"{t} ({n})" for t, n in sorted(info.topic_counts.items())), file=out)
    good = len(paths) - bad
    mean_success = sum(successes) / len(successes) if successes else float("nan")
    print(f"total: {good} good episode(s), {bad} bad, {steps} steps, mean success {mean_success:.3f}, "
          f"{len(instructions)} distinct instruction(s)", file=out)
    return bad


def _image_size(text):
    h, _, w = text.lower().partition("x")
    return (int(h), int(w or h))


def _add_episode_args(p: argparse.ArgumentParser, *, robot: str) -> None:
    """The importers' shared flags: the written episodes' metadata, frame size, numbering and JPEG quality."""
    p.add_argument("--task", default="")
    p.add_argument("--instruction", default="")
    p.add_argument("--robot", default=robot)
    p.add_argument("--success", type=float, default=1.0)
    p.add_argument("--image-size", type=_image_size, default=None, help="resize frames, e.g. 240x320")
    p.add_argument("--start-index", type=int, default=0, help="number of the first episode file")
    p.add_argument("--jpeg-quality", type=int, default=95)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m ditjax.data", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p_inspect = sub.add_parser("inspect", help="list episodes, topics, lengths and instructions of a dataset")
    p_inspect.add_argument("dir")
    p_inspect.add_argument("--check", action="store_true", help="also decode every message (slower)")
    p_import = sub.add_parser("import-ros2", help="convert ROS 2 bag MCAP recordings (one per episode)")
    p_import.add_argument("bags", nargs="+", help="bag .mcap files or bag folders")
    p_import.add_argument("--out", required=True, help="dataset folder to write episode_NNNNNN.mcap into")
    p_import.add_argument("--map", action="append", required=True, metavar="NAME=TOPIC",
                          help="camera NAME=IMAGE_TOPIC, proprio=JOINTSTATE_TOPIC[:FIELD], action=...[:FIELD] "
                               "(FIELD: position|velocity|effort); repeat for each stream")
    p_import.add_argument("--proprio-joints", help="comma-separated joint names to keep for proprio, in order")
    p_import.add_argument("--action-joints", help="comma-separated joint names to keep for actions, in order")
    p_import.add_argument("--fps", type=float, required=True, help="control rate to resample to")
    _add_episode_args(p_import, robot="")
    p_act = sub.add_parser("import-act", help="convert ACT / ALOHA HDF5 episodes (episode_<i>.hdf5; needs h5py)")
    p_act.add_argument("episodes", nargs="+", help=".hdf5 files or folders of them (natural order)")
    p_act.add_argument("--out", required=True, help="dataset folder to write episode_NNNNNN.mcap into")
    p_act.add_argument("--camera", action="append", metavar="NAME[=NEW]", default=None,
                       help="keep this camera (renamed NEW); repeat for each; default every colour camera")
    p_act.add_argument("--fps", type=float, default=ACT_FPS)
    _add_episode_args(p_act, robot="aloha")
    args = parser.parse_args(argv)

    if args.command == "import-act":
        return _import_act(args)
    if args.command == "inspect":
        try:
            return 1 if inspect(args.dir, check=args.check) else 0
        except FileNotFoundError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    try:
        topic_map = TopicMap.parse(args.map, proprio_joints=args.proprio_joints and args.proprio_joints.split(","),
                                   action_joints=args.action_joints and args.action_joints.split(","))
    except ValueError as e:
        parser.error(str(e))
    for i, bag in enumerate(args.bags):
        try:
            ep = import_bag(bag, topic_map, fps=args.fps, task=args.task, instruction=args.instruction,
                            robot=args.robot, success=args.success, image_size=args.image_size)
        except EpisodeError as e:
            print(f"error: {e}", file=sys.stderr)
            return 1
        _write_numbered(args, i, bag, ep)
    return 0


def _write_numbered(args, i: int, source, ep) -> None:
    """An importer's i-th episode into --out, numbered from --start-index, and a line saying so."""
    path = episode_path(pathlib.Path(args.out), args.start_index + i)
    write_episode(path, ep, jpeg_quality=args.jpeg_quality)
    print(f"{source} -> {path} ({ep.num_steps} steps, cameras {list(ep.images)})")


def _import_act(args) -> int:
    cameras = None
    if args.camera:
        cameras = {}
        for spec in args.camera:
            name, _, new = spec.partition("=")
            cameras[name] = new or name
    try:
        files = act_episode_files(args.episodes)
        for i, f in enumerate(files):
            ep = read_act_episode(f, cameras=cameras, image_size=args.image_size, fps=args.fps, task=args.task,
                                  instruction=args.instruction, robot=args.robot, success=args.success)
            _write_numbered(args, i, f, ep)
    except (EpisodeError, ImportError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1 if isinstance(e, EpisodeError) else 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
