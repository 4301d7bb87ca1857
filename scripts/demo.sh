#!/usr/bin/env bash
# The main job on sample_data/: every step that exists so far, chained through folders in out/.
# Re-runs skip steps whose inputs and parameters are unchanged (manifest.json).
set -euo pipefail
cd "$(dirname "$0")/.."
ICI=${ICI:-.venv/bin/ici}
S=sample_data
O=${OUT:-out}
mkdir -p "$O"

echo "== checking the sample data"
"$ICI" inspect "$S/stereo" "$S/orthogonal" "$S/ici" "$S/parking" | tail -n 1

echo "== stereo: calibrate from the board views, rectify the pair, match"
"$ICI" calibrate stereo --camera "left=$S/stereo/calibration_images/left_*.png" \
  --camera "right=$S/stereo/calibration_images/right_*.png" --square-mm 30 -o "$O/stereo_calibration.json" --overwrite
"$ICI" rectify --calib "$O/stereo_calibration.json" --camera "left=$S/stereo/left.png" \
  --camera "right=$S/stereo/right.png" -o "$O/stereo_rectified" --overwrite
"$ICI" match "$O/stereo_rectified/main/left/left.png" "$O/stereo_rectified/main/right/right.png" \
  --min-disparity 0 --max-disparity 79 -o "$O/stereo_match" --overwrite
"$ICI" export-pointcloud "$O/stereo_match" --calib "$O/stereo_rectified/calibration.json" \
  --image "$O/stereo_rectified/main/left/left.png" -o "$O/stereo_points" --overwrite
echo "   the matcher on the simulator's ideal rectified pair, against its exact disparity:"
"$ICI" match "$S/stereo/ground_truth/rectified/left.png" "$S/stereo/ground_truth/rectified/right.png" \
  --min-disparity 16 --max-disparity 71 -o "$O/stereo_gt_match" --overwrite
"$ICI" evaluate "$O/stereo_gt_match/disparity.tif" "$S/stereo/ground_truth/rectified/disparity.tif" \
  --mask "$S/stereo/ground_truth/rectified/nonocc.png" --threshold 1 | tail -n 1

echo "== orthogonal rig: horizontal and vertical pair"
"$ICI" match "$S/orthogonal/reference.png" "$S/orthogonal/right.png" --min-disparity 8 --max-disparity 43 \
  -o "$O/orthogonal_horizontal" --overwrite
"$ICI" match "$S/orthogonal/reference.png" "$S/orthogonal/bottom.png" --vertical --min-disparity 8 \
  --max-disparity 43 -o "$O/orthogonal_vertical" --overwrite
for pair in horizontal vertical; do
  "$ICI" evaluate "$O/orthogonal_$pair/disparity.tif" "$S/orthogonal/ground_truth/disparity_$pair.tif" \
    --mask "$S/orthogonal/ground_truth/nonocc_$pair.png" --threshold 1 | tail -n 1 | sed "s/^/   $pair: /"
done

"$ICI" fuse "$O/orthogonal_horizontal" "$O/orthogonal_vertical" --calib "$S/orthogonal/calibration.json" \
  -o "$O/orthogonal_fused" --overwrite
for mask in horizontal vertical; do
  "$ICI" evaluate "$O/orthogonal_fused/disparity.tif" "$S/orthogonal/ground_truth/disparity_horizontal.tif" \
    --mask "$S/orthogonal/ground_truth/${mask}_structures.png" --threshold 1 | tail -n 1 | sed "s/^/   fused on the $mask structures: /"
done

echo "== ICI: calibrate the line-scan camera and its transport, rectify, match the 9 views, export heights"
"$ICI" calibrate ici --intrinsics "$S/ici/calibration_images/intrinsics/*.png" \
  --transport "$S/ici/calibration_images/transport/positions.json" --square-mm 8 --capture "$S/ici/capture.tif" \
  -o "$O/ici_calibration.json" --overwrite
"$ICI" rectify "$S/ici/capture.tif" --calib "$O/ici_calibration.json" -o "$O/ici_rectified" --overwrite
"$ICI" rectify "$S/ici/capture.tif" --calib "$O/ici_calibration.json" --uncalibrated -o "$O/ici_uncalibrated" --overwrite
"$ICI" match --views "$O/ici_rectified/rectified.tif" --vertical --height-range-mm -0.5,3 --height-step-um 25 \
  -o "$O/ici_match" --overwrite
"$ICI" export-pointcloud "$O/ici_match" --calib "$O/ici_calibration.json" --stack "$O/ici_rectified/rectified.tif" \
  -o "$O/ici_points" --overwrite
echo "   heights above the calibrated stage plane (true: steps 0.5 … 2.5 mm, coins 10 c 1.93 mm, 2 c 1.67 mm):"
"$ICI" measure "$O/ici_points/height_map.tif" --roi-mm step_0.5=-17,-85.5,17,-81.5 --roi-mm step_1.0=-17,-91.5,17,-87.5 \
  --roi-mm step_1.5=-17,-97.5,17,-93.5 --roi-mm step_2.0=-17,-103.5,17,-99.5 --roi-mm step_2.5=-17,-109.5,17,-105.5 \
  --roi-mm coin_10c=-16,-69,-5.5,-59 --roi-mm coin_2c=5.5,-69,15.7,-59

echo "== parking: which spaces are free (dense: rectify, match, points per space prism)"
"$ICI" vacancy --spaces "$S/parking/spaces.json" --pair "$S/parking/left.png" "$S/parking/right.png" \
  --calib "$S/parking/calibration.json" -o "$O/parking_vacancy" --overwrite
echo "   the matcher on the lot's rectified pair:"
"$ICI" match "$S/parking/ground_truth/rectified/left.png" "$S/parking/ground_truth/rectified/right.png" \
  --min-disparity 40 --max-disparity 135 -o "$O/parking_match" --overwrite
"$ICI" evaluate "$O/parking_match/disparity.tif" "$S/parking/ground_truth/rectified/disparity.tif" \
  --mask "$S/parking/ground_truth/rectified/nonocc.png" --threshold 1 | tail -n 1
echo "== done: outputs in $O/"
