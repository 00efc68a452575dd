"""The house rules as tests, so that the one test command (and CI) checks them: ruff (ament's
99 columns, single quotes, pyflakes), mypy on the ROS-free layers, ``__all__`` on every
public module, ``py.typed``."""

import ast
from pathlib import Path
import subprocess
import sys

import pytest

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent


def _tool(name):
    exe = BIN / name
    if not exe.exists():
        pytest.fail(f'{name} is not installed (pip install -e ".[test]")')
    return str(exe)


def test_ruff_is_clean():
    res = subprocess.run([_tool('ruff'), 'check', '--output-format', 'concise', '.'],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr


def test_mypy_is_clean_on_the_ros_free_layers():
    res = subprocess.run([_tool('mypy')], cwd=ROOT, capture_output=True, text=True,
                         timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr


def _modules():
    for pkg in ('nms_nodes', 'nms_msgs_py'):
        for path in sorted((ROOT / pkg).rglob('*.py')):
            if path.name != '__main__.py' and not path.name.startswith('_') \
                    or path.name == '__init__.py':
                yield path


@pytest.mark.parametrize('path', list(_modules()), ids=lambda p: str(p.relative_to(ROOT)))
def test_public_modules_declare_all(path):
    """Every public module says what it exports; every name it lists exists."""
    tree = ast.parse(path.read_text())
    defined = {n.name for n in tree.body if isinstance(n, (ast.FunctionDef, ast.ClassDef))}
    for n in tree.body:
        if isinstance(n, (ast.Assign, ast.AnnAssign)):
            for t in (n.targets if isinstance(n, ast.Assign) else [n.target]):
                defined |= {x.id for x in ast.walk(t) if isinstance(x, ast.Name)}
        elif isinstance(n, (ast.Import, ast.ImportFrom)):
            defined |= {(a.asname or a.name).split('.')[0] for a in n.names}
    has_all = [n for n in tree.body if isinstance(n, ast.Assign)
               and any(isinstance(t, ast.Name) and t.id == '__all__' for t in n.targets)]
    if path.name == '__init__.py' and not any(
            isinstance(n, (ast.FunctionDef, ast.ClassDef, ast.ImportFrom)) for n in tree.body):
        return  # a namespace marker
    assert has_all, f'{path.name}: no __all__'
    names = ast.literal_eval(has_all[0].value)
    missing = [n for n in names if n not in defined and not _lazy(tree, n)]
    assert not missing, missing


def _lazy(tree, name) -> bool:
    """A name served by a module ``__getattr__`` (PEP 562)."""
    return any(isinstance(n, ast.FunctionDef) and n.name == '__getattr__'
               and name in ast.unparse(n) for n in tree.body)


def test_py_typed():
    assert (ROOT / 'nms_nodes' / 'py.typed').is_file()
    assert (ROOT / 'nms_msgs_py' / 'py.typed').is_file()
