# Deployment-like: 5 Hz detections with 200 ms latency fused by the ego-centric Kalman filter transform.
defaults:
  - sim50
  - _self_
mode: kf5hz
