"""Demonstration data: MCAP episodes, ROS 2 import, cached datasets, normalisation, augmentation."""

from ditjax.data.episode import (
    Episode,
    EpisodeError,
    EpisodeInfo,
    episode_path,
    episode_paths,
    read_episode,
    read_episode_info,
    write_episode,
)
