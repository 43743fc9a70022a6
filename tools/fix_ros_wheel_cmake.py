"""Rewrite the build container's Python paths baked into the ROS 2 wheels' CMake exports.

The ros-jazzy-* wheels' `share/*/cmake/*.cmake` export files name the build container's
`/opt/python/cp311-cp311/include/python3.11` and its numpy include dir. Building any
interface package (rosidl's Python generator links against those targets) then fails on
this machine. This rewrites them to this interpreter's include dir and numpy.get_include().
Idempotent: files that no longer contain the container paths are left untouched.
"""
import pathlib
import sys
import sysconfig

import numpy

CONTAINER_PY_INCLUDE = '/opt/python/cp311-cp311/include/python3.11'
CONTAINER_NUMPY_INCLUDE = '/opt/python/cp311-cp311/lib/python3.11/site-packages/numpy/_core/include'


def main(prefix: str) -> int:
    replacements = {
        CONTAINER_NUMPY_INCLUDE: numpy.get_include(),
        CONTAINER_PY_INCLUDE: sysconfig.get_paths()['include'],
    }
    changed = 0
    for path in pathlib.Path(prefix, 'share').glob('*/cmake/*.cmake'):
        text = path.read_text()
        if '/opt/python/cp311-cp311' not in text:
            continue
        for old, new in replacements.items():  # numpy first: it contains the other prefix
            text = text.replace(old, new)
        path.write_text(text)
        changed += 1
    print(f'fix_ros_wheel_cmake: rewrote {changed} CMake export file(s) under {prefix}/share')
    return 0


if __name__ == '__main__':
    sys.exit(main(sys.argv[1] if len(sys.argv) > 1 else sys.prefix))
