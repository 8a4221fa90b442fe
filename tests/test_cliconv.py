"""The command lines' shared conventions (minmpc.cliconv): output paths and plain help text."""

from __future__ import annotations

import pytest

from minmpc.cliconv import OutputPathError, output_dir, output_file, plain_text


def test_help_text_drops_sphinx_markup_and_keeps_the_words():
    doc = ("Fly :func:`minmpc.inproc.run_scenario_inproc` and :class:`~minmpc.sim.world.World`; see ``--out``.\n"
           "\n  second paragraph.\n\nthird.")
    assert plain_text(doc) == ("Fly minmpc.inproc.run_scenario_inproc and World; see --out.\n\n  second paragraph.\n"
                               "\nthird.\n")
    assert plain_text(doc, paragraphs=1) == "Fly minmpc.inproc.run_scenario_inproc and World; see --out.\n"
    assert plain_text(None) == "\n"


def test_output_paths_are_made_or_refused_in_one_line(tmp_path):
    d = output_dir(str(tmp_path / "a" / "b"))
    assert d.is_dir()
    f = output_file(str(tmp_path / "c" / "s.csv"))
    assert f.parent.is_dir() and not f.exists()
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(OutputPathError, match=r"^--out .*file: exists and is not a directory$"):
        output_dir(str(blocker))
    with pytest.raises(OutputPathError, match=r"file: exists and is not a directory$"):  # (the file's folder)
        output_file(str(blocker / "s.csv"))
    with pytest.raises(OutputPathError, match=r"cannot create the directory \(Not a directory\)$"):
        output_dir(str(blocker / "sub" / "deeper"))
    with pytest.raises(OutputPathError, match=r"^--log .*: is a directory$"):
        output_file(str(d), option="--log")
