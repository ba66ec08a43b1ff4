"""Reference checks shared by the tests and ``bench/device_check.py``: the official codes' recorded
fixtures (:mod:`mocha_mvs.testing.fixtures`) and the mixed-precision probe on the real DTU rig
(:mod:`mocha_mvs.testing.precision`).

Each function takes the folder it reads (``../shared`` or the copy that
``tools/prepare_device_carry.sh`` makes) and a device, so the same comparison runs on the CPU in the
tests and on a GPU in the device check. Nothing here reads or writes anything at import.
"""
