"""The controller's MQTT connection (paho-mqtt 2.x, callback API 2, MQTT 5).

One client for the process. It subscribes to every room's sensors, supply mode, forecast and
own valve command (the retained one carries the last ``seq``), hands each message to a callback,
and publishes valve commands (QoS 1, retained, message expiry of two renewals) and statuses
(retained); its last will is the site's availability topic (:mod:`service.topics`). It reconnects
with exponential backoff and resubscribes on every connection; QoS 1 commands published while
the broker is away are queued and delivered when it returns.
"""

from __future__ import annotations

import logging
import ssl
import threading
import uuid
from collections.abc import Callable, Sequence
from typing import Any

import paho.mqtt.client as mqtt
from paho.mqtt.enums import CallbackAPIVersion
from paho.mqtt.packettypes import PacketTypes
from paho.mqtt.properties import Properties

from service.config import MqttSettings
from service.topics import STATUS_QOS, VALVE_COMMAND_QOS, Topics

log = logging.getLogger(__name__)

MessageHandler = Callable[[str, bytes], None]
ONLINE = b"online"
OFFLINE = b"offline"
#: commands the client queues while the broker is away (a day of one room's minute commands)
MAX_QUEUED = 20000


class MqttLink:
    """The connection; ``start`` it, then ``publish_*``; ``stop`` ends it cleanly.

    settings : the broker connection; password : the broker password, or None;
    availability_topic : the will topic; rooms : every room's topics, to subscribe to;
    on_message : called on the network thread with (topic, payload) for every message;
    on_connection : called with True on every (re)connection, False on every loss.
    """

    def __init__(self, settings: MqttSettings, password: str | None, availability_topic: str,
                 rooms: Sequence[Topics], on_message: MessageHandler,
                 on_connection: Callable[[bool], None] | None = None) -> None:
        self.settings = settings
        self.availability_topic = availability_topic
        self._rooms = list(rooms)
        self._on_message_cb = on_message
        self._on_connection_cb = on_connection
        self._connected = threading.Event()
        self._subscribed = threading.Event()  # the first connection's SUBACK arrived
        self._subscribe_mid: int | None = None
        self._stopping = False
        self.connections = 0
        client_id = settings.client_id or f"icnn-mpc-controller-{uuid.uuid4().hex[:8]}"
        client = mqtt.Client(callback_api_version=CallbackAPIVersion.VERSION2,
                             client_id=client_id, protocol=mqtt.MQTTv5)
        if settings.username is not None:
            client.username_pw_set(settings.username, password)
        if settings.tls:
            client.tls_set(
                ca_certs=None if settings.ca_file is None else str(settings.ca_file),
                certfile=None if settings.certfile is None else str(settings.certfile),
                keyfile=None if settings.keyfile is None else str(settings.keyfile),
                tls_version=ssl.PROTOCOL_TLS_CLIENT,
            )
        will = Properties(PacketTypes.WILLMESSAGE)  # type: ignore[no-untyped-call]
        client.will_set(availability_topic, OFFLINE, qos=STATUS_QOS, retain=True,
                        properties=will)
        client.reconnect_delay_set(min_delay=max(1, round(settings.reconnect_min_s)),
                                   max_delay=max(1, round(settings.reconnect_max_s)))
        client.max_queued_messages_set(MAX_QUEUED)
        client.on_connect = self._on_connect
        client.on_disconnect = self._on_disconnect
        client.on_message = self._on_message
        client.on_subscribe = self._on_subscribe
        self._client = client

    @property
    def connected(self) -> bool:
        return self._connected.is_set()

    def start(self) -> None:
        """Connect in the background (retrying until the broker answers) and start the loop."""
        s = self.settings
        self._client.connect_async(s.host, s.port, keepalive=s.keepalive_s)
        self._client.loop_start()

    def wait_connected(self, timeout_s: float) -> bool:
        return self._connected.wait(timeout_s)

    def wait_subscribed(self, timeout_s: float) -> bool:
        """True once the broker acknowledged the subscriptions (its retained messages on them
        follow the acknowledgement on the same connection)."""
        return self._subscribed.wait(timeout_s)

    def stop(self, room_status_offline: Sequence[Topics] = ()) -> None:
        """Mark every room and the site offline, then disconnect (no last will is sent)."""
        self._stopping = True
        if self.connected:
            infos = [self._client.publish(t.controller_status, OFFLINE, qos=STATUS_QOS,
                                          retain=True) for t in room_status_offline]
            infos.append(self._client.publish(self.availability_topic, OFFLINE, qos=STATUS_QOS,
                                              retain=True))
            for info in infos:
                try:
                    info.wait_for_publish(timeout=2.0)
                except (RuntimeError, ValueError):
                    break
        self._client.disconnect()
        self._client.loop_stop()

    # -- publishing -------------------------------------------------------------------------
    def publish_command(self, topics: Topics, payload: bytes, expiry_s: int) -> bool:
        """Queue a valve command; False if the client refused it (its queue is full)."""
        properties = Properties(PacketTypes.PUBLISH)  # type: ignore[no-untyped-call]
        properties.MessageExpiryInterval = int(expiry_s)
        info = self._client.publish(topics.valve_command, payload, qos=VALVE_COMMAND_QOS,
                                    retain=True, properties=properties)
        return info.rc in (mqtt.MQTT_ERR_SUCCESS, mqtt.MQTT_ERR_NO_CONN)

    def publish_status(self, topics: Topics, payload: bytes) -> None:
        self._client.publish(topics.controller_status, payload, qos=STATUS_QOS, retain=True)

    # -- callbacks (network thread) -----------------------------------------------------------
    def _on_connect(self, client: mqtt.Client, userdata: Any, flags: Any, reason: Any,
                    properties: Any) -> None:
        if reason.is_failure:
            log.error("broker %s:%d refused the connection: %s", self.settings.host,
                      self.settings.port, reason)
            return
        subscriptions = []
        for topics in self._rooms:
            subscriptions += [(topics.sensor_wildcard, 1), (topics.forecast_weather, 1),
                              (topics.valve_command, 1)]
        if subscriptions:
            _, self._subscribe_mid = client.subscribe(subscriptions)
        else:
            self._subscribed.set()
        client.publish(self.availability_topic, ONLINE, qos=STATUS_QOS, retain=True)
        self.connections += 1
        self._connected.set()
        log.info("connected to the broker %s:%d (connection %d), %d subscriptions",
                 self.settings.host, self.settings.port, self.connections, len(subscriptions))
        if self._on_connection_cb is not None:
            self._on_connection_cb(True)

    def _on_subscribe(self, client: mqtt.Client, userdata: Any, mid: int, reasons: Any,
                      properties: Any) -> None:
        if mid == self._subscribe_mid:
            self._subscribed.set()

    def _on_disconnect(self, client: mqtt.Client, userdata: Any, flags: Any, reason: Any,
                       properties: Any) -> None:
        was = self._connected.is_set()
        self._connected.clear()
        if self._stopping:
            log.info("disconnected from the broker")
        elif was:
            log.warning("lost the broker (%s); reconnecting with backoff", reason)
            if self._on_connection_cb is not None:
                self._on_connection_cb(False)

    def _on_message(self, client: mqtt.Client, userdata: Any, message: mqtt.MQTTMessage) -> None:
        try:
            self._on_message_cb(message.topic, bytes(message.payload))
        except Exception:  # a bad message must never stop the network thread
            log.exception("unexpected error handling a message on %s", message.topic)
