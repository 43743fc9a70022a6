import sys

from muscle_naf.placeholder import not_implemented


def main(args=None):
    sys.exit(not_implemented('muscle_naf_bringup'))
