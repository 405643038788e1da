"""Loading our Panda model (models/panda.urdf) and the scene models into a MultibodyPlant."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydrake.geometry import CollisionFilterDeclaration, GeometrySet
from pydrake.math import RigidTransform
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import FixedOffsetFrame, ModelInstanceIndex

_PACKAGE = Path(__file__).resolve().parents[1]
# A wheel ships the models inside the package (gamp_drake/models, see pyproject.toml); a checkout/editable install uses the repository's models/.
MODELS_DIR = _PACKAGE / "models" if (_PACKAGE / "models" / "panda.urdf").is_file() else _PACKAGE.parent / "models"
PANDA_URDF = MODELS_DIR / "panda.urdf"
JOINT_NAMES = tuple(f"panda_joint{i}" for i in range(1, 8))
#: Datasheet limits (rad, rad/s, N·m).
Q_LOWER = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
Q_UPPER = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
VELOCITY_LIMIT = np.array([2.175] * 4 + [2.61] * 3)
TORQUE_LIMIT = np.array([87.0] * 4 + [12.0] * 3)
ACCELERATION_LIMIT = np.array([15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0])  # rad/s², datasheet
#: A comfortable configuration with the pen pointing down.
Q_REFERENCE = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 1.9, np.pi / 4])


@dataclass
class PandaModel:
    plant: MultibodyPlant
    model: ModelInstanceIndex
    frames: dict  # name → Frame: "base", "flange", "hand", "pen_tip"

    @property
    def joints(self):
        return [self.plant.GetJointByName(n, self.model) for n in JOINT_NAMES]


def add_panda(plant: MultibodyPlant, X_WBase: RigidTransform | None = None,
              name: str = "panda") -> PandaModel:
    """Parse models/panda.urdf into `plant`, weld its base at X_WBase, add one actuator per joint
    (effort limits from the datasheet) and a `pen_tip` frame; collisions among the robot's own
    bodies are filtered out (its capsules are coarse and must not push each other)."""
    parser = Parser(plant, name)
    (model,) = parser.AddModels(str(PANDA_URDF))
    base = plant.GetFrameByName("panda_link0", model)
    plant.WeldFrames(plant.world_frame(), base, X_WBase or RigidTransform())
    for joint_name, effort in zip(JOINT_NAMES, TORQUE_LIMIT):
        joint = plant.GetJointByName(joint_name, model)
        if not plant.HasJointActuatorNamed(joint_name + "_actuator", model):
            plant.AddJointActuator(joint_name + "_actuator", joint, effort)
    pen = plant.GetBodyByName("pen", model)
    pen_tip = plant.AddFrame(FixedOffsetFrame("pen_tip", pen.body_frame(), RigidTransform([0.0, 0.0, 0.1])))
    frames = {"base": base, "flange": plant.GetFrameByName("panda_link8", model),
              "hand": plant.GetFrameByName("panda_hand", model), "pen_tip": pen_tip}
    return PandaModel(plant, model, frames)


def filter_self_collisions(plant: MultibodyPlant, model: ModelInstanceIndex, scene_graph) -> None:
    """Exclude every collision pair within the robot (call after Finalize, with the SceneGraph)."""
    bodies = [plant.get_body(i) for i in plant.GetBodyIndices(model)]
    geometries = GeometrySet([g for b in bodies for g in plant.GetCollisionGeometriesForBody(b)])
    scene_graph.collision_filter_manager().Apply(
        CollisionFilterDeclaration().ExcludeWithin(geometries))


def add_scene_model(plant: MultibodyPlant, name: str, X_W: RigidTransform | None = None,
                    weld: bool = True, parent=None) -> ModelInstanceIndex:
    """Add models/<name>.sdf (table, paper, paint_container, box, brush); weld it with its model
    frame at X_W unless weld is False (a free body, e.g. a box to push). parent: the frame to
    weld to (default: the world), e.g. a robot's tool frame."""
    path = MODELS_DIR / f"{name}.sdf"
    if not path.is_file():
        raise FileNotFoundError(f"scene model {name!r} not found in {MODELS_DIR}")
    (model,) = Parser(plant, name).AddModels(str(path))
    body = plant.get_body(plant.GetBodyIndices(model)[0])
    # X_W places the model frame; the body sits at its parsed pose in that frame (e.g. the box's
    # centre 3 cm above its base), not at X_W itself.
    X_WB = (X_W or RigidTransform()) @ plant.GetDefaultFloatingBaseBodyPose(body)
    if weld:
        plant.WeldFrames(parent or plant.world_frame(), body.body_frame(), X_WB)
    elif X_W is not None:
        plant.SetDefaultFloatingBaseBodyPose(body, X_WB)
    return model

