//! The JSON schemas of the recording's JSON channels (JSON Schema draft 2020-12; MCAP schema
//! encoding `jsonschema`, message encoding `json`). Foxglove plots any numeric field of them.

/// `/rally/joint_states`: the joints of each observation.
pub const JOINT_STATES: &str = r##"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "rally.JointStates",
  "description": "The robot's joint positions in one observation (contract order; m for the two linear axes, rad for the six revolute joints)",
  "type": "object",
  "properties": {
    "timestamp": {"$ref": "#/$defs/time"},
    "tick": {"type": "integer", "minimum": 0},
    "episode": {"type": "integer", "minimum": 0},
    "sim_time_s": {"type": "number"},
    "name": {"type": "array", "items": {"type": "string"}, "minItems": 8, "maxItems": 8},
    "position": {"type": "array", "items": {"type": ["number", "null"]}, "minItems": 8, "maxItems": 8}
  },
  "required": ["timestamp", "tick", "episode", "sim_time_s", "name", "position"],
  "additionalProperties": false,
  "$defs": {"time": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}, "required": ["sec", "nsec"], "additionalProperties": false}}
}"##;

/// `/rally/ball`: the ball of each observation.
pub const BALL: &str = r##"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "rally.BallState",
  "description": "The ball's position in one observation, m, in the world frame",
  "type": "object",
  "properties": {
    "timestamp": {"$ref": "#/$defs/time"},
    "tick": {"type": "integer", "minimum": 0},
    "episode": {"type": "integer", "minimum": 0},
    "position": {"type": "object", "properties": {"x": {"type": ["number", "null"]}, "y": {"type": ["number", "null"]}, "z": {"type": ["number", "null"]}}, "required": ["x", "y", "z"], "additionalProperties": false}
  },
  "required": ["timestamp", "tick", "episode", "position"],
  "additionalProperties": false,
  "$defs": {"time": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}, "required": ["sec", "nsec"], "additionalProperties": false}}
}"##;

/// `/rally/command`: every command the simulator received, with its timing.
pub const COMMAND: &str = r##"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "rally.Command",
  "description": "A command as the simulator received it: the tick it answers, whether it came in time, its velocities and the three timestamps",
  "type": "object",
  "properties": {
    "timestamp": {"$ref": "#/$defs/time"},
    "tick": {"type": "integer", "minimum": 0},
    "on_time": {"type": "boolean"},
    "standby": {"type": "boolean"},
    "param_hash": {"type": "string", "pattern": "^[0-9a-f]{16}$"},
    "flags": {"type": "integer", "minimum": 0},
    "velocity": {"type": "array", "items": {"type": ["number", "null"]}, "minItems": 8, "maxItems": 8},
    "observation_sent_ns": {"type": ["integer", "null"], "minimum": 0},
    "policy_received_ns": {"type": "integer", "minimum": 0},
    "policy_sent_ns": {"type": "integer", "minimum": 0},
    "simulator_received_ns": {"type": "integer", "minimum": 0},
    "end_to_end_us": {"type": ["number", "null"]},
    "inference_us": {"type": "number"}
  },
  "required": ["timestamp", "tick", "on_time", "standby", "param_hash", "flags", "velocity", "observation_sent_ns", "policy_received_ns", "policy_sent_ns", "simulator_received_ns", "end_to_end_us", "inference_us"],
  "additionalProperties": false,
  "$defs": {"time": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}, "required": ["sec", "nsec"], "additionalProperties": false}}
}"##;

/// `/rally/miss`: every deadline miss with its cause.
pub const MISS: &str = r##"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "rally.Miss",
  "description": "A tick whose command was not in the simulator's hands by its deadline, with its cause (docs/RUNTIME.md, Whose miss it was)",
  "type": "object",
  "properties": {
    "timestamp": {"$ref": "#/$defs/time"},
    "tick": {"type": "integer", "minimum": 0},
    "cause": {"enum": ["no_answer", "simulator_late", "policy_not_polling", "observation_delivery", "policy_slow"]},
    "tick_lateness_ns": {"type": "integer", "minimum": 0},
    "send_took_ns": {"type": "integer", "minimum": 0},
    "deadline_ns": {"type": "integer", "minimum": 0},
    "sent_after_deadline_ns": {"type": ["integer", "null"]},
    "poll_gap_ns": {"type": ["integer", "null"], "minimum": 0},
    "injected": {"type": "boolean", "description": "--inject put a fault on this tick"}
  },
  "required": ["timestamp", "tick", "cause", "tick_lateness_ns", "send_took_ns", "deadline_ns", "sent_after_deadline_ns", "poll_gap_ns", "injected"],
  "additionalProperties": false,
  "$defs": {"time": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}, "required": ["sec", "nsec"], "additionalProperties": false}}
}"##;

/// `/rally/param_swap`: every change of the active parameter hash.
pub const PARAM_SWAP: &str = r##"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "rally.ParamSwap",
  "description": "The policy answered with new parameters: the first command carrying their hash (accepted swaps; a rejected blob never reaches the control thread, so it never shows in the commands)",
  "type": "object",
  "properties": {
    "timestamp": {"$ref": "#/$defs/time"},
    "tick": {"type": "integer", "minimum": 0},
    "previous_hash": {"type": "string", "pattern": "^[0-9a-f]{16}$"},
    "hash": {"type": "string", "pattern": "^[0-9a-f]{16}$"},
    "accepted": {"const": true},
    "swap_ns": {"type": "integer", "minimum": 0},
    "attachment": {"description": "the attachment holding the new blob, or null when the run kept no copy of it", "type": ["string", "null"]}
  },
  "required": ["timestamp", "tick", "previous_hash", "hash", "accepted", "swap_ns"],
  "additionalProperties": false,
  "$defs": {"time": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}, "required": ["sec", "nsec"], "additionalProperties": false}}
}"##;

/// `/rally/config`: one message, the run's configuration.
pub const CONFIG: &str = r##"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "rally.RunConfig",
  "description": "The simulator's configuration of the run, its command line and the policy blob it was started with",
  "type": "object",
  "properties": {
    "schema_version": {"type": "integer"},
    "instance": {"type": "string"},
    "mode": {"enum": ["realtime", "lockstep"]},
    "seed": {"type": "integer", "minimum": 0},
    "throws": {"type": "integer", "minimum": 0},
    "duration_s": {"type": ["number", "null"]},
    "period_us": {"type": "integer"},
    "command_deadline_us": {"type": "integer"},
    "lockstep_timeout_ms": {"type": "integer"},
    "spin_window_us": {"type": "integer"},
    "rehearsal_lead_us": {"type": "string"},
    "phase_calibration_ms": {"type": "integer"},
    "standby_after_us": {"type": ["integer", "null"]},
    "robot_model": {"type": "string"},
    "policy_file": {"type": ["string", "null"]},
    "policy_attachment": {"type": ["string", "null"]},
    "queue_capacity": {"type": "integer"},
    "argv": {"type": "array", "items": {"type": "string"}}
  },
  "required": ["schema_version", "instance", "mode", "seed", "throws", "period_us", "command_deadline_us", "robot_model", "policy_attachment", "queue_capacity", "argv"]
}"##;

/// `/rally/report`: one message at the end, the run report and the recorder's counts.
pub const REPORT: &str = r##"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "rally.RunReport",
  "description": "The run report (docs/RUNTIME.md, Latency accounting) and what the recorder kept and dropped",
  "type": "object",
  "properties": {
    "report": {"type": "object"},
    "recorded": {"type": "integer", "minimum": 0},
    "dropped": {"type": "integer", "minimum": 0}
  },
  "required": ["report", "recorded", "dropped"],
  "additionalProperties": false
}"##;
