"""Multi-camera rig calibration and stereo products."""
