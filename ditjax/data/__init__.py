"""Demonstration data: MCAP episodes, ROS 2 import, cached datasets, normalisation, augmentation."""

from ditjax.data.augment import augment, augment_cameras
from ditjax.data.dataset import (
    Dataset,
    IndexSource,
    batch_indices,
    build_cache,
    device_arrays,
    gather,
    iterate,
    load_dataset,
)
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
from ditjax.data.normalize import NormStats, compute_stats, normalize, stats_from_dict, stats_to_dict, unnormalize
