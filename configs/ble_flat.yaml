# BLE flat (Kolakowski 2021): 6 anchors, one traversal. Split in time (split: 0.5): the first half of
# the RSS slots calibrates every setting (windows, thresholds, weights, path loss, radio map, R, q;
# rules in ssavlad_torch/evaluation/radio_ble.py), the second half evaluates.
# Another run of the same flat: replace `evaluate:` (then all of calibration_df.csv calibrates).
#   ssavlad eval --config configs/ble_flat.yaml --out runs/ble_flat
name: ble_flat
datasets:
  - name: ble_flat
    kind: radio
    format: ble_flat
    calibrate: [../../shared/data/ble_flat/calibration_df.csv]
    evaluate: [../../shared/data/ble_flat/calibration_df.csv]
    split: 0.5
seeds: [0]
