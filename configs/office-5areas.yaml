# Issue 6's place-discovery test bed: 5 areas, 3 laps of 80 m at 1 m/s, 2,307 frames at 320x240. Every
# area visit (~150 frames) could have a key-place within 2 % of the frames, which the README's world
# (24 visits of ~50 frames in 1,153 frames) cannot. `python3 -m keyplaces run --config configs/office-5areas.yaml`
dataset:
  format: synthetic
synthetic:
  route: office
  areas: 5
  laps: 3
  speed_m_s: 1.0
