"""The servo loop's settings, taken from `[servo]` and `[arm]` of the configuration."""

from __future__ import annotations

from dataclasses import dataclass

from harvestd.config import Config


@dataclass(frozen=True)
class ServoSettings:
    period_s: float = 0.008
    reply_timeout_s: float = 0.024
    max_missed_replies: int = 2
    realtime_priority: int = 80
    switch_interval_s: float = 0.0005
    state_poll_hz: float = 10.0
    lookahead_s: float = 0.05
    gain: float = 150.0
    stop_acceleration: float = 10.0
    stop_timeout_s: float = 0.5  # the stop and mode calls after a fault wait this long for their reply
    reconnect_backoff_min_s: float = 0.1
    reconnect_backoff_max_s: float = 5.0
    heartbeat_timeout_s: float = 5.0  # `alive` turns false when no tick started for this long

    @classmethod
    def from_config(cls, config: Config) -> ServoSettings:
        servo, arm = config.servo, config.arm
        return cls(
            period_s=1.0 / servo.rate_hz,
            reply_timeout_s=servo.reply_timeout_s,
            max_missed_replies=servo.max_missed_replies,
            realtime_priority=servo.realtime_priority,
            switch_interval_s=servo.switch_interval_s,
            state_poll_hz=servo.state_poll_hz,
            lookahead_s=arm.servo_lookahead_s,
            gain=arm.servo_gain,
            stop_acceleration=arm.stop_acceleration,
            stop_timeout_s=arm.call_timeout_s,
            reconnect_backoff_min_s=arm.reconnect_backoff_min_s,
            reconnect_backoff_max_s=arm.reconnect_backoff_max_s,
            heartbeat_timeout_s=max(5.0, 2.0 * arm.connect_timeout_s),
        )
