# The office world at walking pace: 8 areas, 4 laps of 80 m at 1 m/s, 3,076 frames at 320x240.
# Issue 7's loop-closure test bed: `python3 -m keyplaces run --config configs/office-3000.yaml`
dataset:
  format: synthetic
synthetic:
  route: office
  laps: 4
  speed_m_s: 1.0
