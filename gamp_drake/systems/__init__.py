"""Drake systems: the Panda model and scene loaders (models/)."""

from .panda import (JOINT_NAMES, MODELS_DIR, PANDA_URDF, Q_LOWER, Q_REFERENCE, Q_UPPER,
                    TORQUE_LIMIT, VELOCITY_LIMIT, PandaModel, add_panda, add_scene_model,
                    filter_self_collisions)

__all__ = ["JOINT_NAMES", "MODELS_DIR", "PANDA_URDF", "Q_LOWER", "Q_REFERENCE", "Q_UPPER",
           "TORQUE_LIMIT", "VELOCITY_LIMIT", "PandaModel", "add_panda", "add_scene_model",
           "filter_self_collisions"]
