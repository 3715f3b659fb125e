"""The direct route's argument table (:mod:`worker.cli.direct`): generated from the
commands' typer annotations by ``python -m worker.cli.fastpath``; do not edit.
"""

from typing import Any

COMMANDS: dict[str, tuple[str, tuple[tuple[Any, ...], ...]]] = {
    'fit': ('worker.cli.fit_run:fit_command', (
        ('input', 'Path', True, (), True, None),
        ('output', 'Path', False, ('-o', '--output'), True, None),
        ('profile', 'str', False, ('--profile',), False, 'auto'),
        ('overrides', 'Path', False, ('--overrides',), False, None),
        ('bake', 'bool', False, ('--bake',), False, False),
        ('clip', 'str', False, ('--clip',), False, None),
        ('physics', 'str', False, ('--physics',), False, 'kinematic'),
        ('max_influences', 'int', False, ('-k', '--max-influences'), False, 4),
        ('membership', 'str', False, ('--membership',), False, None),
        ('weighting', 'str', False, ('--weighting',), False, 'area'),
        ('quiet', 'bool', False, ('-q', '--quiet'), False, False),
        ('verbose', 'bool', False, ('-v', '--verbose'), False, False),
        ('max_file_bytes', 'int', False, ('--max-file-bytes',), False, None),
        ('max_vertices', 'int', False, ('--max-vertices',), False, None),
        ('max_joints', 'int', False, ('--max-joints',), False, None),
        ('max_animation_samples', 'int', False, ('--max-animation-samples',), False, None),
        ('load_seconds', 'float', False, ('--load-seconds',), False, None),
        ('load_memory_bytes', 'int', False, ('--load-memory-bytes',), False, None),
    )),
    'convert': ('worker.cli.fit_run:convert_command', (
        ('input', 'Path', True, (), True, None),
        ('output', 'Path', False, ('-o', '--output'), True, None),
        ('verbose', 'bool', False, ('-v', '--verbose'), False, False),
        ('clip', 'str', False, ('--clip',), False, None),
    )),
}
