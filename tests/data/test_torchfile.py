"""Reading torch files: missing, corrupt, truncated and foreign files give one short error naming the file."""

from __future__ import annotations

import pickle

import pytest
import torch

from gsat.data.frame import DataError
from gsat.data.torchfile import read_torch_file, short_reason
from gsat.train import load_checkpoint


def test_round_trip_and_missing_file(tmp_path):
    path = tmp_path / "a.pt"
    torch.save({"x": torch.arange(3)}, path)
    assert read_torch_file(path, "thing")["x"].tolist() == [0, 1, 2]
    with pytest.raises(FileNotFoundError, match="b.pt: no thing"):
        read_torch_file(tmp_path / "b.pt", "thing")


@pytest.mark.parametrize("content", [b"garbage\n", b"", b"PK\x03\x04 truncated zip"])
def test_corrupt_files_name_the_file_without_torch_advice(tmp_path, content):
    path = tmp_path / "bad.pt"
    path.write_bytes(content)
    with pytest.raises(DataError) as info:
        read_torch_file(path, "gsat checkpoint")
    msg = str(info.value)
    assert msg.startswith(f"{path}: not a readable gsat checkpoint (a corrupt, truncated or foreign file; ")
    assert "\n" not in msg and "weights_only" not in msg  # one line, no advice to turn the safe load off


def test_a_pickle_that_would_run_code_is_refused(tmp_path):
    path = tmp_path / "evil.pt"

    class Evil:
        def __reduce__(self):
            return (print, ("ran",))

    with open(path, "wb") as fh:
        pickle.dump(Evil(), fh, protocol=2)
    with pytest.raises(DataError, match="not a readable gsat checkpoint"):
        read_torch_file(path, "gsat checkpoint")


def test_checkpoint_that_is_not_a_dict(tmp_path):
    path = tmp_path / "list.pt"
    torch.save([1, 2], path)
    with pytest.raises(DataError, match="not a gsat checkpoint \\(a list"):
        load_checkpoint(path)


def test_short_reason_keeps_the_unpicklers_message():
    exc = pickle.UnpicklingError("Weights only load failed. Long advice.\nMore advice.\n"
                                 "Please file an issue: WeightsUnpickler error: Unsupported operand 103\n\nCheck docs.")
    assert short_reason(exc) == "UnpicklingError: Unsupported operand 103"
    assert short_reason(RuntimeError("first line\nsecond")) == "RuntimeError: first line"
    assert short_reason(EOFError()) == "EOFError"
