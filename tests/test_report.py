"""zole.report's marked sections: a run rewrites its own section of a document, nothing else."""
import pytest

from zole.report import check_section, replace_section, section_markers

BEGIN, END = section_markers("run:cpu")
HEAD = "# Results\n\nWritten by hand, kept.\n\n"
TAIL = "\n\n## Speed\n\n| a | b |\n|---|---|\n| 1 | 2 |\n"


def test_the_section_is_replaced_and_the_rest_kept_to_the_character(tmp_path):
    doc = tmp_path / "RESULTS.md"
    other = "<!-- run:paper:begin -->\nthe paper preset's tables\n<!-- run:paper:end -->"
    doc.write_text(HEAD + f"{BEGIN}\nold tables\n{END}" + TAIL + other + "\n")
    replace_section(doc, "run:cpu", "## New\n\n| x |\n")
    assert doc.read_text() == HEAD + f"{BEGIN}\n## New\n\n| x |\n{END}" + TAIL + other + "\n"
    replace_section(doc, "run:cpu", "second run")
    assert doc.read_text() == HEAD + f"{BEGIN}\nsecond run\n{END}" + TAIL + other + "\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["RESULTS.md"]  # no temporary left


def test_markers_are_appended_when_absent_and_a_missing_document_created(tmp_path):
    doc = tmp_path / "RESULTS.md"
    doc.write_text(HEAD + "## Speed\n\n\n")
    replace_section(doc, "run:cpu", "tables")
    assert doc.read_text() == HEAD + f"## Speed\n\n{BEGIN}\ntables\n{END}\n"
    replace_section(doc, "run:cpu", "again")
    assert doc.read_text() == HEAD + f"## Speed\n\n{BEGIN}\nagain\n{END}\n"
    new = tmp_path / "new.md"
    replace_section(new, "run:cpu", "tables")
    assert new.read_text() == f"{BEGIN}\ntables\n{END}\n"


@pytest.mark.parametrize("text", [f"{BEGIN}\n", f"x\n{END}\n", f"{END}\n{BEGIN}\n",
                                  f"{BEGIN}\n{END}\n{BEGIN}\n{END}\n"])
def test_broken_markers_are_refused_and_the_document_left_as_it_was(tmp_path, text):
    doc = tmp_path / "RESULTS.md"
    doc.write_text(text)
    with pytest.raises(ValueError, match="run:cpu:begin"):
        check_section(doc, "run:cpu")
    with pytest.raises(ValueError, match=str(doc)):
        replace_section(doc, "run:cpu", "tables")
    assert doc.read_text() == text


def test_a_document_in_a_missing_folder_is_refused(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        check_section(tmp_path / "missing" / "RESULTS.md", "run:cpu")
    check_section(tmp_path / "RESULTS.md", "run:cpu")  # absent but creatable: fine
