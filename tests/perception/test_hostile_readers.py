"""Readers open regular files only: a FIFO (or a link to one) where a dataset has a yaml, a PCD, a CODD snippet, a
manifest or the data folder itself is refused with a DatasetError naming it, never opened (which would block the
reader forever). Each read runs in a thread with a timeout, and a blocked reader is released, so a regression fails
rather than hangs."""

import errno
import os
import subprocess
import sys
from pathlib import Path

import pytest

from coopenv.sources.replay import ReplaySource
from perception.datasets.common import DatasetError
from perception.datasets.opv2v import OPV2V, read_pcd, write_frame
from perception.datasets.recordings import open_recording
from perception.datasets.samples import open_frames
from tests.perception.test_codd import write_snippet
from tests.perception.test_opv2v import synthetic_frame
from tests.waiting import raised_within

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no FIFOs on this platform")
TIMEOUT = 10.0


def release(fifo) -> None:
    """Open ``fifo`` for writing and close it at once: a reader blocked in ``open`` gets an empty file."""
    try:
        os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
    except OSError as error:  # ENXIO: nobody is reading it; ENOENT: already gone
        if error.errno not in (errno.ENXIO, errno.ENOENT):
            raise


def error_of(call, *fifos) -> BaseException | None:
    """What ``call()`` raises (None if it returns); fails the test, after releasing the ``fifos``, if it is still
    running after :data:`TIMEOUT` seconds."""
    return raised_within(call, TIMEOUT, unblock=lambda: [release(fifo) for fifo in fifos],
                         what=f"the reader of a FIFO ({', '.join(map(str, fifos))})")


CHILD = """
import sys
sys.path.insert(0, {root!r})
from perception.datasets.codd import CODD
from perception.datasets.recordings import open_recording
try:
    {call}
except Exception as error:
    print(type(error).__name__ + ":", error)
"""


def error_in_child(call: str, *fifos) -> str:
    """``TypeName: message`` of what ``call`` (a line of Python) raises in a child process, for readers that hold
    the GIL while they block (h5py opens a file so); fails the test, after releasing the ``fifos`` and killing
    the child, if it is still running after :data:`TIMEOUT` seconds."""
    child = subprocess.Popen([sys.executable, "-c", CHILD.format(root=str(ROOT), call=call)], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    try:
        out, err = child.communicate(timeout=TIMEOUT + 20)  # + the child's imports
    except subprocess.TimeoutExpired:
        for fifo in fifos:
            release(fifo)
        child.kill()
        child.communicate()
        pytest.fail(f"the reader blocked on a FIFO ({', '.join(map(str, fifos))})")
    assert child.returncode == 0, err
    return out.strip()


@pytest.fixture
def scenario(tmp_path):
    """An OPV2V split with one scenario of two frames; returns (root, the first CAV folder)."""
    root = tmp_path / "split"
    for t in range(2):
        write_frame(synthetic_frame(timestamp=t / 10), root / "town")
    cav = sorted((root / "town").iterdir())[0]
    return root, cav


def replay_two(root):
    """The second frame of the recording at ``root`` as :class:`ReplaySource` serves it."""
    source = ReplaySource(root, episode="town")
    source.reset()
    return source.step()


def as_fifo(path):
    """Replace the file at ``path`` by a FIFO of the same name."""
    path.unlink()
    os.mkfifo(path)
    return path


@pytest.mark.parametrize("suffix", [".yaml", ".pcd"])
def test_a_fifo_frame_file_is_refused_by_every_reader(scenario, suffix):
    root, cav = scenario
    fifo = as_fifo(cav / f"000002{suffix}")
    for read in (lambda: OPV2V(root).frame("town", 1), lambda: open_frames(root)[1], lambda: replay_two(root)):
        error = error_of(read, fifo)
        assert isinstance(error, DatasetError), error
        assert str(fifo) in str(error) and "must be a regular file" in str(error)
    assert len(OPV2V(root).frame("town", 0).cavs) == 3  # the rest still reads


def test_a_link_to_a_fifo_is_refused(scenario, tmp_path):
    root, cav = scenario
    os.mkfifo(root / "pipe")
    (cav / "000000.pcd").unlink()
    (cav / "000000.pcd").symlink_to(root / "pipe")
    error = error_of(lambda: OPV2V(root).frame("town", 0), root / "pipe")
    assert isinstance(error, DatasetError) and "must be a regular file" in str(error)
    assert str(cav / "000000.pcd") in str(error)


def test_read_pcd_refuses_a_fifo(tmp_path):
    fifo = tmp_path / "cloud.pcd"
    os.mkfifo(fifo)
    error = error_of(lambda: read_pcd(fifo), fifo)
    assert isinstance(error, DatasetError) and str(fifo) in str(error)


def test_a_fifo_snippet_is_refused(tmp_path):
    write_snippet(tmp_path / "a.hdf5")
    fifo = tmp_path / "b.hdf5"
    os.mkfifo(fifo)
    for call in (f"CODD({str(tmp_path)!r})", f"CODD({str(fifo)!r})", f"open_recording({str(tmp_path)!r})"):
        error = error_in_child(call, fifo)
        assert error.startswith("DatasetError:") and str(fifo) in error and "must be a regular file" in error, error


def test_a_fifo_as_the_data_folder_is_refused(tmp_path):
    fifo = tmp_path / "data"
    os.mkfifo(fifo)
    for read in (lambda: open_recording(fifo), lambda: open_frames(fifo), lambda: ReplaySource(fifo)):
        error = error_of(read, fifo)
        assert isinstance(error, DatasetError) and str(fifo) in str(error), error


def test_regular_file_keeps_links_inside_the_root(tmp_path):
    from perception.datasets.common import regular_file

    (tmp_path / "root").mkdir()
    (tmp_path / "outside.yaml").write_text("a: 1\n")
    (tmp_path / "root" / "kept.yaml").write_text("a: 1\n")
    (tmp_path / "root" / "in.yaml").symlink_to("kept.yaml")
    (tmp_path / "root" / "out.yaml").symlink_to(tmp_path / "outside.yaml")
    assert regular_file(tmp_path / "root" / "in.yaml", tmp_path / "root") == (tmp_path / "root" / "kept.yaml").resolve()
    with pytest.raises(DatasetError, match="outside the dataset root"):
        regular_file(tmp_path / "root" / "out.yaml", tmp_path / "root")
    with pytest.raises(DatasetError, match="must be a regular file"):
        regular_file(tmp_path / "root", tmp_path)
    with pytest.raises(DatasetError, match="missing"):
        regular_file(tmp_path / "root" / "none.yaml", tmp_path / "root")
