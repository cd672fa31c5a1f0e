from pathlib import Path

import tomllib

ROOT = Path(__file__).resolve().parents[1]


def _listed_packages():
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    return set(cfg["packages"]), cfg["package-dir"]


def test_every_package_folder_is_listed_in_pyproject():
    listed, package_dir = _listed_packages()
    roots = {"deformnet_rl": ROOT / "deformnet_rl", **{k: ROOT / v for k, v in package_dir.items()}}
    found = set()
    for name, folder in roots.items():
        for init in folder.rglob("__init__.py"):
            rel = init.parent.relative_to(folder)
            found.add(".".join([name, *rel.parts]))
    # folders holding only config files are listed too (setuptools warns about unlisted data folders)
    data = set()
    for name, folder in roots.items():
        for yaml in folder.rglob("*.yaml"):
            rel = yaml.parent.relative_to(folder)
            if not (yaml.parent / "__init__.py").exists():
                data.add(".".join([name, *rel.parts]))
    assert found - listed == set(), f"package folders missing from pyproject's packages: {sorted(found - listed)}"
    assert data - listed == set(), f"config folders missing from pyproject's packages: {sorted(data - listed)}"
    assert listed - found - data == set(), f"pyproject lists packages that do not exist: {sorted(listed - found - data)}"


def test_library_never_imports_the_task_suite_or_recipes():
    offenders = []
    for path in (ROOT / "deformnet_rl").rglob("*.py"):
        text = path.read_text()
        for banned in ("import deformnet_envs", "from deformnet_envs", "deformnet_recipes", "import genesis"):
            if banned in text:
                offenders.append(f"{path.relative_to(ROOT)}: {banned}")
    assert not offenders, offenders
