"""The edge image's HEALTHCHECK: a LISTEN socket on the port, read from /proc/net/tcp[6]."""

import socket

from edgedrive.edge.health import is_listening, listening_ports, main

TABLE = """\
  sl  local_address rem_address   st tx_queue rx_queue tr tm->when retrnsmt   uid  timeout inode
   0: 0100007F:1B58 00000000:0000 0A 00000000:00000000 00:00000000 00000000     0        0 1 1 0 100 0 0 10 0
   1: 0100007F:1B59 0100007F:9C40 01 00000000:00000000 00:00000000 00000000     0        0 2 1 0 20 4 30 10 -1
"""


def test_listening_ports_known_answer():
    # 0x1B58 = 7000 listens (0A); 0x1B59 = 7001 is an established connection (01)
    assert listening_ports(TABLE.splitlines()) == {7000}
    assert listening_ports(["garbage", ""]) == set()


def test_is_listening_sees_a_real_socket_and_not_a_closed_one():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        assert not is_listening(port)  # bound, not listening yet
        s.listen(1)
        assert is_listening(port)
        assert main(["--port", str(port)]) == 0
    assert not is_listening(port)
    assert main(["--port", str(port)]) == 1


def test_missing_tables_mean_unhealthy(tmp_path):
    assert not is_listening(7000, [str(tmp_path / "nope")])
