"""The task suite: ACT's two ALOHA sim tasks (Zhao et al. 2023), the paper's ALOHA pick-place (language), pen
uncap and sushi cut, and the Franka toast and wipe tasks; one module per task."""

from envs.tasks.franka_toast import FrankaToast
from envs.tasks.franka_wipe import FrankaWipe
from envs.tasks.insertion import Insertion, InsertionActContacts
from envs.tasks.pen_uncap import PenUncap
from envs.tasks.pick_place import PickPlace
from envs.tasks.sushi_cut import SushiCut
from envs.tasks.transfer_cube import TransferCube, TransferCubeActContacts

REGISTRY = {cls.name: cls for cls in (TransferCube, Insertion, PickPlace, PenUncap, SushiCut, FrankaToast,
                                               FrankaWipe, TransferCubeActContacts, InsertionActContacts)}
