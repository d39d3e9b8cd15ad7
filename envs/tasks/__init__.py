"""ALOHA sim tasks ported from ACT (Zhao et al. 2023): one module per task."""

from envs.tasks.insertion import Insertion
from envs.tasks.transfer_cube import TransferCube

REGISTRY = {cls.name: cls for cls in (TransferCube, Insertion)}
