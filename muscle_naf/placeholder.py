"""Entry point used by executables whose real implementation has not landed yet."""
import sys


def not_implemented(name: str) -> int:
    print(f'{name}: not implemented yet (see the open issues)', file=sys.stderr)
    return 1
