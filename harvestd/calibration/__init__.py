"""`harvestd calibrate`: the camera's extrinsics by hand-eye calibration with a ChArUco board.

Modules: `setup` (the two fixed transforms of eye-to-hand and eye-in-hand, and their configuration keys),
`board` (the board's OpenCV model, found in a colour frame, its pose), `views` (the arm poses that keep the
board in view and the arm clear of the plant), `hand_eye` (`cv2.calibrateHandEye`, the per-pose residuals
and the checks that refuse a wrong answer), `procedure` (the arm driven through the poses, a view at each),
`fragment` (the result as a configuration fragment). `docs/calibration.md` describes the procedure.
"""
