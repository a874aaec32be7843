"""tank_bringup_scripts.shm: which Fast DDS shared-memory files of a domain no live process holds,
and their removal; on files in a temporary directory, held by real processes (one maps a file,
one holds another open), as /proc shows them."""
from __future__ import annotations

import subprocess
import sys

from tank_bringup_scripts.shm import (DOMAIN_GAIN, PORT_BASE, clear_stale_shared_memory, domain_port_files,
                                      shm_in_use, stale_files)

HOLD = r"""
import mmap, sys
mapped = open(sys.argv[1], "r+b")
view = mmap.mmap(mapped.fileno(), 0)
mapped.close()  # only the mapping holds it now
held = open(sys.argv[2], "rb")
print("holding", flush=True)
sys.stdin.read()
"""


def test_domain_port_files_are_the_three_files_of_each_port_of_the_domain():
    files = domain_port_files(3)
    first, last = PORT_BASE + 3 * DOMAIN_GAIN, PORT_BASE + 4 * DOMAIN_GAIN - 1
    assert len(files) == 3 * DOMAIN_GAIN
    assert {f"fastrtps_port{first}", f"fastrtps_port{first}_el", f"sem.fastrtps_port{last}_mutex"} <= set(files)
    assert f"fastrtps_port{last + 1}" not in files and f"fastrtps_port{first - 1}" not in files


def test_stale_files_are_the_domains_port_files_nobody_uses():
    port = PORT_BASE + 2 * DOMAIN_GAIN + 11
    present = [f"fastrtps_port{port}", f"fastrtps_port{port}_el", f"sem.fastrtps_port{port}_mutex",
               f"fastrtps_port{port + 2}", f"fastrtps_port{port + DOMAIN_GAIN}",  # the next domain's
               "fastrtps_0123456789abcdef", "sem.mp-abc"]  # a participant's segment, another program's
    assert stale_files(2, present, in_use={f"fastrtps_port{port + 2}"}) == sorted(present[:3])
    assert stale_files(2, [], in_use=()) == []


def test_clear_removes_only_what_no_live_process_holds(tmp_path):
    port = PORT_BASE + 5 * DOMAIN_GAIN + 13
    names = [f"fastrtps_port{port}", f"fastrtps_port{port}_el", f"sem.fastrtps_port{port}_mutex",
             f"fastrtps_port{port + 2}", f"fastrtps_port{port + 2}_el", "fastrtps_port7000"]
    for name in names:
        (tmp_path / name).write_bytes(b"\0" * 4096)
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(tmp_path / names[3]), str(tmp_path / names[4])],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "holding"
        assert {names[3], names[4]} <= shm_in_use(shm=tmp_path)
        assert clear_stale_shared_memory(5, shm=tmp_path) == sorted(names[:3])
        assert sorted(p.name for p in tmp_path.iterdir()) == sorted(names[3:])  # the held ones, another domain's
        assert clear_stale_shared_memory(5, shm=tmp_path) == []
    finally:
        holder.stdin.close()
        holder.wait(10)
    assert clear_stale_shared_memory(5, shm=tmp_path) == sorted(names[3:5])  # its holder is gone
    assert clear_stale_shared_memory(5, shm=tmp_path / "missing") == []
