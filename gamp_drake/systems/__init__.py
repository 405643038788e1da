"""Drake systems: the policy and learned-model LeafSystems, the discriminator monitor, `Add…`
helpers and diagram builders (model diagram, the hardware-equivalent Panda), executions,
Meshcat output, and the Panda model and scene loaders (models/)."""

from .diagrams import ModelDiagram, NoiseReplay, add_policy, build_model_diagram, run_model_diagram
from .discriminator_system import DiscriminatorSystem
from .executions import ExecutionSetup, arm_configuration_for_tip, execute, execute_many, panda_executor
from .hardware import HardwareDiagram, build_hardware_diagram, reference_tip_position, run_hardware
from .panda import (JOINT_NAMES, MODELS_DIR, PANDA_URDF, Q_LOWER, Q_REFERENCE, Q_UPPER,
                    TORQUE_LIMIT, VELOCITY_LIMIT, PandaModel, add_panda, add_scene_model,
                    filter_self_collisions)
from .policy_system import LearnedDynamicsSystem, PolicySystem
from .visualization import diagram_picture, draw_trace, export_html

__all__ = ["ModelDiagram", "NoiseReplay", "add_policy", "build_model_diagram", "run_model_diagram",
           "DiscriminatorSystem", "ExecutionSetup", "arm_configuration_for_tip", "execute", "execute_many",
           "panda_executor", "HardwareDiagram", "build_hardware_diagram", "reference_tip_position",
           "run_hardware", "JOINT_NAMES", "MODELS_DIR", "PANDA_URDF", "Q_LOWER", "Q_REFERENCE", "Q_UPPER",
           "TORQUE_LIMIT", "VELOCITY_LIMIT", "PandaModel", "add_panda", "add_scene_model",
           "filter_self_collisions", "LearnedDynamicsSystem", "PolicySystem", "diagram_picture",
           "draw_trace", "export_html"]
