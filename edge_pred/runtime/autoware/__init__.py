"""serve's `autoware` interface: Autoware's TrackedObjects in, PredictedObjects out, over rmw_zenoh.

- `types`: the Autoware message definitions shipped in `msg/` (Apache-2.0), their RIHS01 type hashes and
  `ros2msg` schema texts (rosbags' type store);
- `messages`: the CDR codec of TrackedObjects and PredictedObjects and the field mapping to and from the
  pipeline's PerceptionFrame / PredictionFrame;
- `rmw_zenoh`: rmw_zenoh's wire: topic key expressions, per-sample attachments, liveliness tokens.
"""
