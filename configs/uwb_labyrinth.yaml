# libRSF Labyrinth (UWB): differential drive from the real wheel velocities + range-only EKF, against
# dead reckoning and per-epoch multilateration. One 30 s recording: split in time (split: 0.5): the
# first half of the epochs calibrates (range bias / sigma, odometry noise scale), the second evaluates.
# Another recording: replace `evaluate:` (then the whole calibration file calibrates).
#   ssavlad eval --config configs/uwb_labyrinth.yaml --out runs/uwb_labyrinth
name: uwb_labyrinth
datasets:
  - name: uwb_labyrinth
    kind: radio
    format: librsf
    calibrate: [../../shared/data/uwb_labyrinth/Indoor_UWB_Input.txt]
    evaluate: [../../shared/data/uwb_labyrinth/Indoor_UWB_Input.txt]
    split: 0.5
seeds: [0]
