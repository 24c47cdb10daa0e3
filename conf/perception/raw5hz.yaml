# No KF: the same 5 Hz, 200 ms detections held until the next one.
defaults:
  - sim50
  - _self_
mode: raw5hz
