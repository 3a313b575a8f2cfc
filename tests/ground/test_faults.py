"""The fault relays on loopback: what they lose, delay, duplicate, reorder, stall and reset."""

import socket
import time

import pytest

from ground.ports import free_tcp_port, free_udp_ports
from ground.soak.faults import MAX_BACKLOG_BYTES, LinkFaults, TcpRelay, UdpRelay


def udp_socket(port=0):
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", port))
    s.settimeout(0.5)
    return s


def drain(sock, until_quiet_s=0.3):
    got = []
    sock.settimeout(until_quiet_s)
    while True:
        try:
            data = sock.recv(65535)
        except TimeoutError:
            return got
        got.append((time.monotonic(), data))


def through(faults, n=400, seed=0):
    """Datagrams 0..n-1 sent through a relay with ``faults``; what arrived (times, payload ints)."""
    (target_port,) = free_udp_ports(1)
    with udp_socket(target_port) as far, udp_socket() as near, \
            UdpRelay(("127.0.0.1", 0), ("127.0.0.1", target_port), seed=seed, faults=faults) as relay:
        sent, got = {}, []
        for i in range(n):
            sent[i] = time.monotonic()
            near.sendto(i.to_bytes(4, "big"), relay.listen)
            if i % 50 == 49:
                got += drain(far, 0.02)  # read as we go: a socket buffer holds ~250 small datagrams
        got += drain(far)
        return sent, [(t, int.from_bytes(d, "big")) for t, d in got], relay.counters


def test_a_relay_without_faults_passes_every_datagram_in_order_both_ways():
    (target_port,) = free_udp_ports(1)
    with udp_socket(target_port) as far, udp_socket() as near, \
            UdpRelay(("127.0.0.1", 0), ("127.0.0.1", target_port)) as relay:
        for i in range(20):
            near.sendto(bytes([i]), relay.listen)
        assert [d for _, d in drain(far)] == [bytes([i]) for i in range(20)]
        far.sendto(b"reply", near.getsockname())  # a reply to the relay's own socket...
        _, src = near.recvfrom(10)                 # (sanity: this one went direct)
        assert src == far.getsockname()
        sent_from_relay = relay.counters["forwarded"]
        # ...and to the relay's far socket: it goes back to whoever last sent to the relay.
        far.sendto(b"back", _far_address(relay))
        assert near.recv(10) == b"back"
        deadline = time.monotonic() + 1.0  # the relay counts a datagram once sendto has returned
        while relay.counters["forwarded"] < sent_from_relay + 1 and time.monotonic() < deadline:
            time.sleep(0.005)
        assert relay.counters["forwarded"] == sent_from_relay + 1


def _far_address(relay: UdpRelay):
    return relay._far.getsockname()


def test_loss_is_seeded_and_near_its_probability():
    _, got_a, counters = through(LinkFaults(loss=0.3), seed=7)
    _, got_b, _ = through(LinkFaults(loss=0.3), seed=7)
    assert [i for _, i in got_a] == [i for _, i in got_b]  # the same seed loses the same datagrams
    assert 0.22 <= counters["lost"] / 400 <= 0.38
    assert counters["received"] == 400 and counters["forwarded"] == 400 - counters["lost"]


def test_delay_holds_every_datagram_and_jitter_reorders():
    sent, got, _ = through(LinkFaults(delay_s=0.08), n=50)
    assert len(got) == 50
    assert min(t - sent[i] for t, i in got) >= 0.08
    _, got, _ = through(LinkFaults(jitter_s=0.05), n=200)
    order = [i for _, i in got]
    assert sorted(order) == list(range(200)) and order != list(range(200))


def test_duplicates_and_reordering_are_counted():
    _, got, counters = through(LinkFaults(duplicate=0.2, reorder=0.2), n=300)
    order = [i for _, i in got]
    assert len(order) == 300 + counters["duplicated"] and counters["duplicated"] > 20
    assert set(order) == set(range(300))
    assert counters["reordered"] > 20
    assert any(a > b for a, b in zip(order, order[1:], strict=False))


def test_a_stall_holds_datagrams_and_releases_them_after():
    (target_port,) = free_udp_ports(1)
    with udp_socket(target_port) as far, udp_socket() as near, \
            UdpRelay(("127.0.0.1", 0), ("127.0.0.1", target_port), faults=LinkFaults(stalled=True)) as relay:
        for i in range(5):
            near.sendto(bytes([i]), relay.listen)
        assert drain(far, 0.2) == []
        relay.set_faults(LinkFaults())
        assert [d for _, d in drain(far)] == [bytes([i]) for i in range(5)]


def test_only_loopback_and_sane_faults_are_accepted():
    with pytest.raises(ValueError, match="loopback"):
        UdpRelay(("0.0.0.0", 0), ("127.0.0.1", 9))
    with pytest.raises(ValueError, match="loopback"):
        TcpRelay(("127.0.0.1", 0), ("192.168.1.1", 7447))
    with pytest.raises(ValueError, match="probability"):
        LinkFaults(loss=1.5)
    with pytest.raises(ValueError, match="delay_s"):
        LinkFaults(delay_s=-1)


def echo_server():
    srv = socket.socket()
    srv.bind(("127.0.0.1", free_tcp_port()))
    srv.listen(4)
    srv.settimeout(2.0)
    return srv


def test_tcp_relay_passes_bytes_delays_stalls_and_resets():
    with echo_server() as srv, TcpRelay(("127.0.0.1", 0), srv.getsockname(), faults=LinkFaults(delay_s=0.05)) as relay:
        client = socket.create_connection(relay.listen, timeout=2.0)
        upstream, _ = srv.accept()
        upstream.settimeout(2.0)
        t0 = time.monotonic()
        client.sendall(b"hello")
        assert upstream.recv(10) == b"hello" and time.monotonic() - t0 >= 0.05
        relay.set_faults(LinkFaults(stalled=True))
        client.sendall(b"held")
        upstream.settimeout(0.2)
        with pytest.raises(TimeoutError):
            upstream.recv(10)
        relay.set_faults(LinkFaults())
        upstream.settimeout(2.0)
        assert upstream.recv(10) == b"held"
        upstream.sendall(b"back")
        assert client.recv(10) == b"back"
        relay.reset(refuse_s=0.3)
        with pytest.raises((ConnectionResetError, BrokenPipeError)):
            for _ in range(50):  # the RST arrives; the next read or write sees it
                client.sendall(b"x")
                time.sleep(0.01)
                if client.recv(10) == b"":
                    raise ConnectionResetError
        client.close()
        upstream.close()
        deadline = time.monotonic() + 3.0
        while relay.counters["resets"] == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert relay.counters["resets"] == 1 and relay.connections == 0
        time.sleep(0.4)  # after the refusal window, connections are carried again
        again = socket.create_connection(relay.listen, timeout=2.0)
        up2, _ = srv.accept()
        again.sendall(b"ok")
        up2.settimeout(2.0)
        assert up2.recv(10) == b"ok"
        again.close()
        up2.close()


def test_tcp_relay_passes_a_half_close_after_the_bytes_before_it_and_the_other_way_goes_on():
    with echo_server() as srv, TcpRelay(("127.0.0.1", 0), srv.getsockname(), faults=LinkFaults(delay_s=0.05)) as relay:
        client = socket.create_connection(relay.listen, timeout=2.0)
        upstream, _ = srv.accept()
        upstream.settimeout(2.0)
        client.sendall(b"request")
        client.shutdown(socket.SHUT_WR)  # the client is done sending, and waits for the answer
        got = b""
        while (chunk := upstream.recv(100)) != b"":
            got += chunk
        assert got == b"request"  # every byte, then the FIN
        upstream.sendall(b"answer")
        upstream.shutdown(socket.SHUT_WR)
        got = b""
        while (chunk := client.recv(100)) != b"":
            got += chunk
        assert got == b"answer"
        deadline = time.monotonic() + 2.0
        while relay.connections and time.monotonic() < deadline:
            time.sleep(0.01)
        assert relay.connections == 0  # both ways shut: the pair is closed
        client.close()
        upstream.close()


def test_tcp_relay_cuts_a_connection_whose_stalled_backlog_passes_its_bytes_limit():
    with echo_server() as srv, TcpRelay(("127.0.0.1", 0), srv.getsockname(), faults=LinkFaults(stalled=True)) as relay:
        client = socket.create_connection(relay.listen, timeout=2.0)
        upstream, _ = srv.accept()
        block = bytes(1 << 16)
        try:  # reset by the relay once past the limit (a send timeout would mean it never was)
            for _ in range(4 * MAX_BACKLOG_BYTES // len(block)):
                client.sendall(block)
        except (ConnectionResetError, BrokenPipeError):
            pass
        deadline = time.monotonic() + 2.0
        while relay.counters["overflow"] == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert relay.counters["overflow"] == 1
        assert relay.counters["bytes_in"] <= MAX_BACKLOG_BYTES
        client.close()
        upstream.close()
