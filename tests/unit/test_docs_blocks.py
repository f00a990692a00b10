"""The documentation's blocks are all accounted for: each fence names its language, each shell
block's recipe is well formed (``tests/live/test_docs.py`` runs them), the scenario and the Python
examples are valid; and the harness reads shell lines as bash does."""

from __future__ import annotations

import shutil
import tomllib

import pytest
from docblocks import KEYS, SETUPS, commands, read_blocks, strip_comment
from helpers import ROOT, scalar_plant_toml

from sdnloop.scenario import load_scenario

BLOCKS = read_blocks()


def test_the_documents_have_shell_blocks_to_run():
    names = {b.path.name for b in BLOCKS if b.shell}
    assert "README.md" in names
    assert sum(b.shell for b in BLOCKS) >= 10


@pytest.mark.parametrize("block", BLOCKS, ids=[b.name for b in BLOCKS])
def test_every_block_names_its_language_and_every_recipe_is_well_formed(block):
    # an unlabelled fence could hide a command from the test that runs the shell blocks
    assert block.lang, f"{block.name}: a fenced block without a language (sh, text, toml, python, ...)"
    if not block.shell:
        assert not block.recipe, f"{block.name}: a doc-run recipe on a {block.lang} block runs nothing"
        return
    assert set(block.recipe) <= KEYS, f"{block.name}: unknown recipe keys {set(block.recipe) - KEYS}"
    for name in " ".join(block.recipe.get("setup", [])).split():
        assert name in SETUPS, f"{block.name}: unknown setup {name!r}"
    if "dry-run" in block.recipe:
        assert block.recipe.get("why"), f"{block.name}: a command that does not run as written says why"
        for rule in block.recipe["dry-run"]:
            text, sep, _ = rule.partition("=>")
            assert sep and any(c.startswith(text.strip()) for c in commands(block.text)), \
                f"{block.name}: dry-run {rule!r} names no command of the block"
    for key in ("stays", "together"):
        for prefix in block.recipe.get(key, []):
            assert any(c.startswith(prefix) for c in commands(block.text)), \
                f"{block.name}: {key} {prefix!r} names no command of the block"
    assert commands(block.text), f"{block.name}: a shell block with no command"


def test_the_scenario_blocks_are_scenarios_the_loader_takes(tmp_path):
    tomls = [b for b in BLOCKS if b.lang == "toml"]
    assert tomls
    shutil.copytree(ROOT / "examples", tmp_path, dirs_exist_ok=True)  # the files a scenario names
    for block in tomls:
        text = block.text
        if "A" not in tomllib.loads(text):  # a fragment (a flow's table): on the paper's plant
            text = scalar_plant_toml(2) + text
        path = tmp_path / "block.toml"
        path.write_text(text, encoding="utf-8")
        load_scenario(path)  # raises, naming the field, on anything the loader refuses


def test_the_python_blocks_compile():
    for block in (b for b in BLOCKS if b.lang == "python"):
        compile(block.text, block.name, "exec")


def test_shell_lines_are_read_as_bash_reads_them():
    assert strip_comment("sdnloop check x.mcap   # a comment") == "sdnloop check x.mcap"
    assert strip_comment("sdnloop hset --delays 'a#b'") == "sdnloop hset --delays 'a#b'"
    assert strip_comment('echo "#not" # yes') == 'echo "#not"'
    assert strip_comment("a#b") == "a#b"  # bash starts a comment only after white space
    text = "sdnloop sweep --param h=1 \\\n    --out o   # tail\n\n# alone\nsdnloop info x &\n"
    assert commands(text) == ["sdnloop sweep --param h=1 --out o", "sdnloop info x &"]


def test_the_readme_starts_with_the_newcomers_two_commands():
    first = next(b for b in BLOCKS if b.path == ROOT / "README.md")
    lines = commands(first.text)
    assert lines[:2] == ["make demo", "make test"]


def _block(text: str, **recipe: str):
    from docblocks import Block
    return Block(ROOT / "README.md", 1, "sh", text, {k.replace("_", "-"): [v] for k, v in recipe.items()})


def test_a_check_may_fail_only_the_rules_its_recipe_says_load_moves(tmp_path):
    from docblocks import BlockRun, fresh_folder, user_env
    timing = "printf 'deadline_rule  pass\\ntiming  FAIL  late\\n'; exit 1\n"
    BlockRun(_block(timing, load_moves="timing"), fresh_folder(tmp_path / "a"), user_env()).run()
    moves = {"load_moves": "timing"}
    for text, recipe in ((timing, {}),  # no recipe: every failure fails the block
                         ("printf 'deadline_rule  FAIL\\ntiming  FAIL\\n'; exit 1\n", moves),
                         ("printf 'timing  FAIL\\n'; exit 2\n", moves)):
        with pytest.raises(AssertionError, match="exited with"):
            BlockRun(_block(text, **recipe), fresh_folder(tmp_path / str(len(text) + len(recipe))),
                     user_env()).run()


def test_a_fresh_shell_finds_sdnloop_only_after_the_venv_is_activated(tmp_path):
    from docblocks import BlockRun, fresh_folder, user_env
    work, fresh = fresh_folder(tmp_path), user_env(active=False)
    BlockRun(_block(". .venv/bin/activate\ncommand -v sdnloop\n", cwd="root"), work, fresh).run()
    with pytest.raises(AssertionError, match="exited with"):
        BlockRun(_block("command -v sdnloop\n", cwd="root"), work, fresh).run()


def test_only_another_projects_program_may_print_a_traceback(tmp_path):
    from docblocks import BlockRun, fresh_folder, user_env
    text = "printf 'Traceback (most recent call last):\\n'\n"
    ran = BlockRun(_block(text, foreign="printf"), fresh_folder(tmp_path / "a"), user_env()).run()
    assert "other programs' output" in ran.output
    with pytest.raises(AssertionError, match="printed a traceback"):
        BlockRun(_block(text), fresh_folder(tmp_path / "b"), user_env()).run()
