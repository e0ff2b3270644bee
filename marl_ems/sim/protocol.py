"""The TraCI protocol ids the adapter subscribes to and reads (traci.constants values, stable
across SUMO versions, so the constants module need not be imported at module load; checked
against traci.constants in the tests), and SUMO's signal state letters."""

from __future__ import annotations

VAR_SPEED = 0x40
VAR_LANE_ID = 0x51
VAR_LANEPOSITION = 0x56
VAR_LEADER = 0x68
VAR_FOLLOWER = 0x78
# the lane-area values (traci subscribes to them; libsumo reads getters)
LAST_STEP_OCCUPANCY = 0x13
LAST_STEP_VEHICLE_HALTING_NUMBER = 0x14

# As few variables as the snapshot needs: each one costs in every step's result conversion.
# The lane index comes from the lane id (a table built once), not from a variable of its own.
OTHER_VARS = [VAR_SPEED, VAR_LANE_ID, VAR_LANEPOSITION]
CAV_VARS = [*OTHER_VARS, VAR_LEADER, VAR_FOLLOWER]
E2_VARS = [LAST_STEP_VEHICLE_HALTING_NUMBER, LAST_STEP_OCCUPANCY]

# A link's state letter -> the corridor movement's state; anything else stops it: 'r'.
SIGNAL = {"G": "G", "g": "G", "y": "y", "Y": "y"}
