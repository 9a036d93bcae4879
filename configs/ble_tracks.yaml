# BLE tracks (Danis 2021): 12 receivers, one beacon. Split across tracks, by a fixed rule written here
# before any number was seen: the tracks in alphabetical order, odd positions (1st, 3rd, 5th)
# calibrate, even positions (2nd, 4th) evaluate. Fixes at 2 Hz.
# Other tracks of the same setup: replace `evaluate:`.
#   ssavlad eval --config configs/ble_tracks.yaml --out runs/ble_tracks
name: ble_tracks
datasets:
  - name: ble_tracks
    kind: radio
    format: ble_tracks
    calibrate:
      - ../../shared/data/ble_tracks/trk/rectangular_without_rotation_all_sensors.mbd
      - ../../shared/data/ble_tracks/trk/straight_03_all_sensors.mbd
      - ../../shared/data/ble_tracks/trk/zigzagging_without_rotation_all_sensors.mbd
    evaluate:
      - ../../shared/data/ble_tracks/trk/straight_01_all_sensors.mbd
      - ../../shared/data/ble_tracks/trk/straight_05_all_sensors.mbd
seeds: [0]
