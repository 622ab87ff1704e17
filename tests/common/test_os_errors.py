"""describe_os_error: one line naming the output a failed write was for, never a stage's temporary name,
never a copy's source."""

from __future__ import annotations

import errno
import os

from attnimp_sumo.common.files import describe_os_error


def test_a_write_inside_a_staging_folder_names_the_output_folder() -> None:
    beside = OSError(errno.ENOSPC, "No space left on device", f"/d/.run.{os.getpid()}.ab12.tmp/vehicles.parquet")
    inside = OSError(errno.ENOSPC, "No space left on device", f"/d/run/.run.{os.getpid()}.ab12.tmp/x/y.parquet")
    assert describe_os_error(beside) == "/d/run: cannot write vehicles.parquet there (No space left on device)"
    assert describe_os_error(inside) == "/d/run: cannot write x/y.parquet there (No space left on device)"


def test_a_full_disk_names_a_copys_destination_and_else_the_commands_output() -> None:
    copy = OSError(errno.ENOSPC, "No space left on device", "/in/city.net.xml", None, "/out/city.net.xml")
    assert describe_os_error(copy) == "/out/city.net.xml: No space left on device"
    denied = OSError(errno.EACCES, "Permission denied", "/in/city.net.xml", None, "/out/city.net.xml")
    assert describe_os_error(denied) == "/in/city.net.xml: Permission denied"  # reading the source failed
    unnamed = OSError(errno.EDQUOT, "Error writing bytes to file. Detail: [errno 122] Disk quota exceeded")
    assert describe_os_error(unnamed, "scores.parquet").startswith("scores.parquet: cannot write there (")
    assert describe_os_error(OSError(errno.EPIPE, "Broken pipe"), "scores.parquet") == "Broken pipe"
