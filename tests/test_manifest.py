"""The shipped files under docs/ are the ones docs/MANIFEST.sha256 lists, byte for byte.

This pins the integrity of what is shipped (run artefacts: final policies, their configs, compact
results, figures), not the behaviour of the code: the code is tested on runs it makes itself
(tests/test_pipeline.py). After changing a shipped file on purpose, write the manifest again:

    python -c "from dass_mjx import provenance; provenance.write_manifest('docs')"
"""

from pathlib import Path

import pytest

from dass_mjx import provenance

DOCS = Path(__file__).resolve().parents[1] / "docs"
# docs/ holds compact results only (run outputs go to results/, ignored): its largest files are the
# final policies of the gpu-scale design runs (docs/pipeline-gpu and the stages its variants
# changed, 0.37 MB for each (256, 256) one)
MAX_BYTES = 9_000_000


def test_the_manifest_lists_every_shipped_file_with_its_checksum():
    problems = provenance.check_manifest(DOCS)
    assert not problems, (
        f"docs/ differs from docs/{provenance.MANIFEST}: {problems}; if the change is meant, "
        "write the manifest again (see this file's docstring)"
    )


def test_docs_stay_small():
    sizes = {rel: (DOCS / rel).stat().st_size for rel in provenance.manifest_files(DOCS)}
    total = sum(sizes.values()) + (DOCS / provenance.MANIFEST).stat().st_size
    largest = sorted(sizes, key=sizes.get, reverse=True)[:5]
    assert total <= MAX_BYTES, f"docs/ holds {total} bytes (at most {MAX_BYTES}); largest: {largest}"


def test_check_manifest_names_every_missing_changed_and_unlisted_file(tmp_path):
    (tmp_path / "run" / "A").mkdir(parents=True)
    (tmp_path / "run" / "A" / "policy.npz").write_bytes(b"weights")
    (tmp_path / "run" / "README.md").write_text("findings")
    (tmp_path / "run" / "gone.json").write_text("{}")
    path = provenance.write_manifest(tmp_path / "run")
    assert path.name == provenance.MANIFEST and provenance.check_manifest(tmp_path / "run") == []
    lines = path.read_text().splitlines()
    assert [line.split("  ")[1] for line in lines] == ["A/policy.npz", "README.md", "gone.json"]
    assert lines[0].split("  ")[0] == provenance.file_sha256(tmp_path / "run" / "A" / "policy.npz")
    (tmp_path / "run" / "A" / "policy.npz").write_bytes(b"other weights")
    (tmp_path / "run" / "gone.json").unlink()
    (tmp_path / "run" / "A" / "metrics.jsonl").write_text("{}\n")
    assert provenance.check_manifest(tmp_path / "run") == [
        "missing: gone.json",
        "changed: A/policy.npz",
        "not listed: A/metrics.jsonl",
    ]
    path.write_text(path.read_text() + "not a line\n")
    with pytest.raises(ValueError, match=r"MANIFEST.sha256:4: expected"):
        provenance.check_manifest(tmp_path / "run")
