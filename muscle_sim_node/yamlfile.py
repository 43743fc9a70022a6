"""Reading a YAML definition file (a layout, a skeleton model) with one-line errors. ROS-free."""
from __future__ import annotations

import pathlib

import yaml


def read_mapping(path: pathlib.Path, error, what: str) -> dict:
    """The top-level mapping of the YAML file at path; anything else raises error(source,
    field, problem) naming the file and '<yaml>', '<file>' or '<top>' (what: 'layout', ...)."""
    source = str(path)
    try:
        data = yaml.safe_load(path.read_text(encoding='utf-8'))
    except yaml.YAMLError as err:
        mark = getattr(err, 'problem_mark', None)
        at = f' at line {mark.line + 1}, column {mark.column + 1}' if mark is not None else ''
        problem = getattr(err, 'problem', None) or type(err).__name__
        raise error(source, '<yaml>', f'not valid YAML{at}: {problem}') from None
    except UnicodeDecodeError as err:
        raise error(source, '<file>', f'not UTF-8 text (byte {err.start})') from None
    except OSError as err:
        raise error(source, '<file>', f'cannot read: {err.strerror or err}') from None
    if not isinstance(data, dict):
        raise error(source, '<top>', f'a {what} file must be a mapping')
    return data
