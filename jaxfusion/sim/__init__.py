"""Trajectories, the robot's controller, the closed-loop simulator and the SIM scenarios."""

from .controller import PIDGains as PIDGains
from .controller import default_gains as default_gains
from .controller import feedforward as feedforward
from .scenarios import SCENARIOS as SCENARIOS
from .scenarios import Scenario as Scenario
from .scenarios import SensorNoise as SensorNoise
from .scenarios import get_scenario as get_scenario
from .scenarios import sim1 as sim1
from .scenarios import sim2 as sim2
from .scenarios import sim3 as sim3
from .simulator import SimLog as SimLog
from .simulator import initial_state as initial_state
from .simulator import simulate as simulate
from .simulator import simulate_jit as simulate_jit
from .simulator import still_record as still_record
from .trajectory import Path as Path
from .trajectory import Trajectory as Trajectory
from .trajectory import default_path as default_path
from .trajectory import hold_trajectory as hold_trajectory
from .trajectory import is_clockwise as is_clockwise
from .trajectory import make_trajectory as make_trajectory
