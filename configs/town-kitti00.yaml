# A town built along KITTI 00's ground-truth track (3.7 km, many loops), every second pose (2,271
# frames), at half KITTI's resolution and field of view, KITTI's stereo baseline.
# `python3 -m keyplaces run --config configs/town-kitti00.yaml`, from the folder where the relative
# trajectory paths below resolve (the project root beside ../shared/data); point them at your own
# copy of KITTI's poses/00.txt and sequences/00/times.txt otherwise.
dataset:
  format: synthetic
synthetic:
  route: trajectory
  trajectory_file: ../shared/data/trajectories/kitti_00_gt_poses.txt
  trajectory_times_file: ../shared/data/trajectories/kitti_00_times.txt
  trajectory_stride: 2
  width: 620
  height: 188
  hfov_deg: 82.0
  baseline_m: 0.54
