"""Loopback zenoh sessions: clients connect to serve's listen endpoint; a publisher waits for a subscriber."""

from __future__ import annotations

import time

from edge_pred.runtime.zenoh_session import connect_config, listen_config, open_session, wait_for_subscriber


def test_a_publisher_waits_for_a_real_subscriber_before_its_first_put(tmp_path, loopback_zenoh):
    config_path, port = loopback_zenoh
    assert "127.0.0.1" in connect_config(config_path).get_json("connect/endpoints")
    server = open_session(listen_config(config_path))
    client = open_session(connect_config(config_path))
    try:
        publisher = client.declare_publisher("edge_pred/test/wait")
        assert not wait_for_subscriber(publisher, 0.5)  # nobody subscribed yet
        received = []
        subscriber = server.declare_subscriber("edge_pred/test/wait", lambda s: received.append(s.payload.to_bytes()))
        assert wait_for_subscriber(publisher, 10.0)
        publisher.put(b"first")
        deadline = time.monotonic() + 5.0
        while not received and time.monotonic() < deadline:
            time.sleep(0.02)
        assert received == [b"first"]
        subscriber.undeclare()
    finally:
        client.close()
        server.close()
