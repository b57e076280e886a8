"""The rig configuration: one YAML file, validated against a schema at load.

Every key carries its unit in its name (``_s``, ``_rad``, ``_v``, ``_nm``, ...).
Unknown keys are errors, numbers must be finite, and all problems are
reported at once with their dotted path (``controller.arm.poles_rad_s: must
be > 0``).  ``--set key.path=value`` overrides go through the same validation.
"""

from __future__ import annotations

import os
import re
from collections.abc import Hashable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from gripd.errors import ConfigError

# --------------------------------------------------------------------------- schema helpers

Pos = Annotated[float, Field(gt=0)]
NonNeg = Annotated[float, Field(ge=0)]


class _Section(BaseModel):
    # strict: a YAML `true` or `"0.002"` is not a number (lax mode coerced both silently)
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True, strict=True)


# --------------------------------------------------------------------------- sections


class RigConfig(_Section):
    """Identity and base timing of the rig."""

    name: Annotated[str, Field(pattern=r"^[A-Za-z0-9_-]{1,64}$")] = "sim"
    #: control period; also the simulator's step and the controllers' sample time
    period_s: Annotated[float, Field(ge=0.0005, le=0.1)] = 0.002


class ArmModel(_Section):
    """Identified arm model (19): A2 u = θ'' + B2 θ' + ξ2."""

    a_rad_per_v_s2: Pos = 13.0
    b_per_s: NonNeg = 2.8
    #: ξ2, the Coulomb friction (5); the arm friction compensation uses it
    coulomb_rad_s2: NonNeg = 7.41
    #: static friction (breakaway) as a multiple of ξ2
    stiction_ratio: Annotated[float, Field(ge=1, le=5)] = 1.1


class FingerModel(_Section):
    """Identified finger model (17): A1c u_c = Γ'' + B1 Γ' + ξ1."""

    a_nm_per_v_s2: Pos = 17.0
    b_per_s: NonNeg = 0.8


class ModelConfig(_Section):
    """The plant models the controllers are designed from (paper section 4.1)."""

    arm: ArmModel = ArmModel()
    finger: FingerModel = FingerModel()


class LoopGains(_Section):
    #: all closed-loop poles placed at -poles_rad_s (34)
    poles_rad_s: Pos
    #: poles of the anti-windup observer; default twice the closed-loop poles
    antiwindup_poles_rad_s: Pos | None = None


class PidConfig(_Section):
    """Classical PID baseline: (s + p)^3 pole placement with a filtered derivative."""

    #: derivative filter pole as a multiple of the loop's poles
    derivative_filter_ratio: Annotated[float, Field(ge=2, le=100)] = 10.0


class ArmFrictionConfig(_Section):
    """Friction and encoder counts in the arm loop (docs/control.md, section 4b).

    ``compensation: false`` and ``observer: false`` give the paper's plain GPI.
    """

    #: Coulomb feed-forward ξ2/A2 in the move's direction, and the breakaway handled
    #: from the model's stiction ratio (model.arm.coulomb_rad_s2, stiction_ratio)
    compensation: bool = True
    #: until the arm is seen moving, the feed-forward is this share of the reference's
    #: speed over smoothing_rad_s (at most all of it)
    smoothing_rad_s: Pos = 1.0e-3
    #: still not moving with the voltage past the model's breakaway: the held voltage
    #: climbs at this rate (friction higher than the model's); 0 leaves it to the loop
    breakaway_ramp_v_per_s: NonNeg = 10.0
    #: holding still with the error inside the encoder count, the held voltage decays
    #: with this time constant (s; 0 keeps it): static friction holds the arm anyway,
    #: and the next move should not start from a voltage wound up against it
    hold_leak_s: NonNeg = 0.1
    #: the loop sees the arm position estimated from the model inside the measured
    #: encoder count, not the count itself (no quantisation steps through the gains)
    observer: bool = True
    #: how much of the estimate's correction back into the count goes into its velocity
    observer_gain: Annotated[float, Field(gt=0, le=1)] = 0.1
    #: the same for the estimate's drive bias (what the model's friction and gain miss)
    observer_bias_gain: Annotated[float, Field(ge=0, le=1)] = 0.003


class ControllerConfig(_Section):
    kind: Literal["gpi", "pid"] = "gpi"
    #: how the GPI compensator (31) becomes a difference equation (docs/control.md)
    discretisation: Literal["tustin", "pole_placement"] = "tustin"
    arm: LoopGains = LoopGains(poles_rad_s=90.0)
    finger: LoopGains = LoopGains(poles_rad_s=30.0)
    #: add the coupling-torque compensation Γ/(k n) of eq. (6) to the finger voltage
    coupling_compensation: bool = True
    #: add the flatness-based nominal input x* (24) to the feedback
    feedforward: bool = True
    #: a tick without a fresh encoder reading (a lost frame; staleness faults after
    #: safety.stale_ticks): ``predict`` feeds the arm controller the position
    #: extrapolated at the last measured velocity, ``hold`` the last reading (which
    #: the high-gain arm loop answers with a kick of several volts)
    arm_missed_reading: Literal["predict", "hold"] = "predict"
    #: friction and encoder-resolution handling of the arm loop (all off: the paper's GPI)
    arm_friction: ArmFrictionConfig = ArmFrictionConfig()
    pid: PidConfig = PidConfig()


class LimitsConfig(_Section):
    """Saturation of the amplifiers and soft limits that fault the rig."""

    arm_voltage_v: Annotated[float, Field(gt=0, le=10.0)] = 10.0
    finger_voltage_v: Annotated[float, Field(gt=0, le=0.3)] = 0.3
    arm_position_min_rad: float = -0.5
    arm_position_max_rad: float = 2.0
    arm_velocity_max_rad_s: Pos = 3.0
    finger_torque_max_nm: Pos = 0.1

    @model_validator(mode="after")
    def _ordered(self) -> LimitsConfig:
        if self.arm_position_min_rad >= self.arm_position_max_rad:
            raise ValueError("arm_position_min_rad must be below arm_position_max_rad")
        return self


class SequenceConfig(_Section):
    """The grasp-and-move cycle (section 4.3, Fig. 8)."""

    home_position_rad: float = 0.0
    object_position_rad: float = 1.3
    move_duration_s: Pos = 7.0
    #: how long the arm holds at the object (I.P. on) before carrying it home
    hold_s: Pos = 5.0
    return_duration_s: Pos = 7.0
    #: the arm counts as arrived when |θ* - θ| stays below this at the end of a move
    arrive_tolerance_rad: Pos = 0.005
    arrive_timeout_s: Pos = 1.0
    approach_voltage_v: float = 0.14
    approach_timeout_s: Pos = 3.0
    #: impact detector (37): |Γ - Γ_free| > impact_threshold_nm for impact_debounce_ticks
    impact_threshold_nm: Pos = 3.0e-4
    impact_debounce_ticks: Annotated[int, Field(ge=1, le=50)] = 1
    contact_torque_nm: float = 0.01
    grasp_torque_nm: float = 0.04
    #: the torque tracks contact_torque_nm until |error| < track_tolerance_nm for track_settle_s
    track_tolerance_nm: Pos = 1.0e-3
    track_settle_s: NonNeg = 0.3
    track_timeout_s: Pos = 2.0
    ramp_duration_s: Pos = 1.0
    release_voltage_v: float = -0.15
    release_duration_s: Pos = 0.6
    #: while the grasp should hold (from the ramp to the release), Γ below
    #: lost_fraction × Γ* for lost_s is ``lost``; a dip that comes back sooner ``slipped``
    lost_fraction: Annotated[float, Field(gt=0, lt=1)] = 0.5
    lost_s: Pos = 0.1
    #: fault: ``lost`` is a fault (the finger off, the rig latched); event: an ``info``
    #: event, and the cycle goes on (its outcome is ``lost`` all the same)
    lost_action: Literal["fault", "event"] = "fault"
    #: `gripd simulate` stops here (the paper's experiment lasts 20 s)
    end_s: Pos = 20.0


class SafetyConfig(_Section):
    #: a sensor with no fresh reading for this many ticks faults the rig
    stale_ticks: Annotated[int, Field(ge=1, le=1000)] = 3
    #: an encoder step larger than this in one tick is implausible
    max_encoder_step_rad: Pos = 0.05
    #: streamed setpoints: no new one within this time triggers deadman_action
    deadman_s: Pos = 0.2
    deadman_action: Literal["hold", "fault"] = "hold"


class LoopConfig(_Section):
    """Timing and real-time set-up of the control thread."""

    #: wall: a tick every wall_period_s of real time (the rig); stepped (test rigs only):
    #: tick k starts when the boards' emulator has answered tick k-1 in full, so that
    #: the run is the same tick by tick on any host (docs/architecture.md, "Timing")
    clock: Literal["wall", "stepped"] = "wall"
    #: wall-clock pacing; default: rig.period_s.  Larger only for slow emulated hosts.
    #: On the stepped clock a floor between tick starts (the recording keeps up)
    wall_period_s: Annotated[float, Field(ge=0.0005, le=1.0)] | None = None
    #: stepped clock: a tick waits this long (real time) at most for the rig's TICK_DONE,
    #: then runs without it (counted in the stats as step_timeouts; a test harness failure
    #: unless the emulator was killed)
    step_timeout_s: Annotated[float, Field(gt=0, le=600)] = 10.0
    #: busy-wait this long before each deadline instead of sleeping through it
    spin_s: Annotated[float, Field(ge=0, le=0.01)] = 0.0002
    #: wall clock: tick a twin of the supervisor on its own simulated plant in that spin,
    #: when at least half of it is left, so the tick's code is in the CPU's caches when
    #: the deadline comes (gripd.rehearsal; its outputs go nowhere)
    rehearse: bool = True
    #: SCHED_FIFO priority of the control thread; 0 keeps SCHED_OTHER
    priority: Annotated[int, Field(ge=0, le=99)] = 80
    cpu: Annotated[int, Field(ge=0, le=1023)] | None = None
    mlock: bool = True
    gc_freeze: bool = True
    #: ring of per-tick rows handed to the recorder and telemetry (ticks)
    ring_ticks: Annotated[int, Field(ge=64, le=1 << 22)] = 8192
    #: where recording, status line and API run: a separate process (no GIL contention
    #: with the control thread) or a thread of the control process (for comparison only)
    io: Literal["process", "thread"] = "process"
    #: the I/O side looks at the rings this often when nothing pokes it (events and
    #: command replies poke it): the recording's and telemetry's pace.  Longer only where
    #: its CPU counts more than that pace (the stepped HIL in the VM: 0.1)
    io_poll_s: Annotated[float, Field(ge=0.001, le=1.0)] = 0.01
    #: the I/O side (recording, API) taking no ticks from the ring this long, once it has
    #: started, is a fault (io_stalled): outputs zero, exit 1, and systemd restarts gripd
    io_stall_s: Annotated[float, Field(ge=0.5, le=60)] = 3.0


# --- hardware: nominal physical description, shared by the simulator and the calibration


class BeamConfig(_Section):
    """The flexible finger: a spring-steel strip clamped at the motor."""

    length_m: Pos = 0.07
    width_m: Pos = 0.01
    thickness_m: Pos = 0.00055
    youngs_modulus_pa: Pos = 200e9
    density_kg_m3: Pos = 7850.0
    #: extra mass at the tip (contact pad)
    tip_mass_kg: NonNeg = 0.0
    damping_ratio: Annotated[float, Field(ge=0, le=1)] = 0.02


class FingerHardware(_Section):
    gear_ratio: Pos = 100.0
    #: k = k_m k_a, motor-side torque per amplifier volt
    motor_torque_constant_nm_per_v: Pos = 0.008
    beam: BeamConfig = BeamConfig()


class ArmHardware(_Section):
    gear_ratio: Pos = 50.0
    encoder_resolution_rad: Pos = 7.0e-5


class BridgeHardware(_Section):
    """Strain-gauge half bridge (two active gauges) at the beam root, amplifier, ADC."""

    gauge_factor: Pos = 2.16
    gauge_resistance_ohm: Pos = 120.2
    excitation_v: Pos = 5.0
    amplifier_gain: Pos = 500.0
    adc_bits: Annotated[int, Field(ge=8, le=32)] = 24
    #: the ADC reads ±adc_full_scale_v
    adc_full_scale_v: Pos = 5.0


class HardwareConfig(_Section):
    arm: ArmHardware = ArmHardware()
    finger: FingerHardware = FingerHardware()
    bridge: BridgeHardware = BridgeHardware()


# --- simulator truth


class SimArm(_Section):
    a_rad_per_v_s2: Pos = 13.0
    b_per_s: NonNeg = 2.8
    coulomb_rad_s2: NonNeg = 7.41
    #: static friction as a multiple of the Coulomb level (>= 1)
    stiction_ratio: Annotated[float, Field(ge=1, le=5)] = 1.1
    initial_position_rad: float = 0.0


class SimFinger(_Section):
    """Finger motor in output coordinates, eq. (7); the beam comes from hardware.finger.beam."""

    motor_gain_rad_per_v_s2: Pos | None = None  # default: model a_nm_per_v_s2 / c
    motor_damping_per_s: NonNeg = 0.8
    #: Coulomb friction as an acceleration, ξ0 = ξ1 / c; default from ξ1 = 2.02 N·m/s²
    coulomb_rad_s2: NonNeg | None = None
    stiction_ratio: Annotated[float, Field(ge=1, le=5)] = 1.1
    #: multiplies the beam stiffness c = 3EI/l (robustness runs); calibration unaffected
    stiffness_scale: Annotated[float, Field(gt=0, le=10)] = 1.0


class SimObject(_Section):
    present: bool = True
    #: finger angle (from its rest position) at which it touches the object
    angle_rad: float = 0.1
    stiffness_nm_per_rad: Pos = 120.0
    damping_nm_s_per_rad: NonNeg = 0.05
    #: the object is taken away at this time (from driver open): the finger closes on air
    removed_at_s: NonNeg | None = None
    #: the object slides in the finger from this time (from driver open): its surface
    #: recedes by slide_rad, at a constant rate over slide_s, and stays there
    slide_at_s: NonNeg | None = None
    slide_rad: float = 0.0
    slide_s: Annotated[float, Field(gt=0, le=10)] = 0.05


class SimBridge(_Section):
    #: white noise at the amplifier output (rms)
    noise_v: NonNeg = 1.0e-3
    #: offset at the amplifier output (tare removes it)
    offset_v: float = 0.0


class SimConfig(_Section):
    seed: Annotated[int, Field(ge=0)] = 1
    #: Coulomb friction level of both motors as coefficients of (17)/(19)
    arm: SimArm = SimArm()
    finger: SimFinger = SimFinger()
    object: SimObject = SimObject()
    bridge: SimBridge = SimBridge()
    #: integration sub-step; default chosen from the contact stiffness (see gripd.sim.rig)
    max_substep_s: Annotated[float, Field(gt=0, le=0.002)] | None = None


# --- drivers


class CalibrationConfig(_Section):
    """Strain-gauge calibration owned by the driver; gain follows from hardware.bridge."""

    offset_counts: float = 0.0
    #: where the I/O process saves a tare's offset (atomically); read at open when it exists
    file: str | None = None


class _DriverBase(_Section):
    calibration: CalibrationConfig = CalibrationConfig()


class SimFaults(_Section):
    """Fault knobs of the simulated driver, for tests (times from driver open)."""

    freeze_arm_after_s: NonNeg | None = None
    freeze_finger_after_s: NonNeg | None = None
    #: each reading is lost with this probability (both sensors)
    drop_probability: Annotated[float, Field(ge=0, le=1)] = 0.0
    nan_after_s: NonNeg | None = None
    #: the encoder reports a position no motion could reach
    out_of_range_after_s: NonNeg | None = None
    #: readings arrive this many ticks late
    latency_ticks: Annotated[int, Field(ge=0, le=1000)] = 0
    bridge_fault: Literal["open", "short", "saturate"] | None = None
    bridge_fault_after_s: NonNeg = 0.0
    write_fail_after_s: NonNeg | None = None
    #: read blocks for stall_s once, at this time (a hung bus; stops the watchdog pings)
    stall_after_s: NonNeg | None = None
    stall_s: Annotated[float, Field(gt=0, le=60)] = 2.0
    #: read raises an unexpected exception (a bug, not a driver error): the daemon must
    #: still write zero on its way down
    crash_after_s: NonNeg | None = None


class SimDriverConfig(_DriverBase):
    kind: Literal["sim"] = "sim"
    faults: SimFaults = SimFaults()


class _BoardLinkBase(_DriverBase):
    """Drivers that talk to the I/O boards (docs/protocol.md) over a link."""

    #: a send refused because the transmit queue is full (ENOBUFS) skips the sends of the
    #: next 1, 2, 4, ... ticks, never more than this many (the loop never blocks on a send)
    tx_backoff_max_ticks: Annotated[int, Field(ge=1, le=100)] = 8


class SocketCanDriverConfig(_BoardLinkBase):
    kind: Literal["socketcan"]
    #: any python-can interface; "virtual" serves in-process tests
    interface: str = "socketcan"
    channel: str = "can0"
    bitrate: Annotated[int, Field(gt=0)] = 1_000_000
    #: the SYNC goes out this long before each deadline so the answers are in at the deadline
    sync_lead_s: Annotated[float, Field(gt=0, le=0.05)] = 0.0006
    #: recover: BUS_ERROR only while the bus is off; fault: a bus-off latches BUS_ERROR
    #: until the driver is reopened
    bus_off_policy: Literal["recover", "fault"] = "recover"


class SerialDriverConfig(_BoardLinkBase):
    kind: Literal["serial"]
    port: str = "/dev/ttyUSB0"
    baudrate: Annotated[int, Field(gt=0)] = 1_000_000
    sync_lead_s: Annotated[float, Field(gt=0, le=0.05)] = 0.0008
    #: ask for ASYNC_LOW_LATENCY (ftdi_sio: a 1 ms latency timer); a refusal (e.g. a pty)
    #: is not an error, health() reports it
    low_latency: bool = True


DriverConfig = Annotated[
    SimDriverConfig | SocketCanDriverConfig | SerialDriverConfig, Field(discriminator="kind")
]


class EmulatorFaults(_Section):
    """Fault knobs of `gripd emulate`.

    Times are on the emulator's clock, from its start: plant time in lock-step (counted
    in SYNC periods, so every fault falls on the same tick on any host), real time in
    wall-clock mode.  The random knobs draw from one generator seeded with ``seed``,
    one draw per frame and knob, in the order the frames are sent.
    """

    #: each sensor frame (ENCODER, STRAIN) is lost with this probability
    drop_probability: Annotated[float, Field(ge=0, le=1)] = 0.0
    #: from this time on, the sensor frames of drop_burst_ticks consecutive SYNCs are lost
    drop_burst_at_s: NonNeg | None = None
    drop_burst_ticks: Annotated[int, Field(ge=1, le=1_000_000)] = 3
    #: sensor frames go out this long after the SYNC they answer (lock-step: rounded to
    #: whole ticks, at least one; the frame goes out in the answer of that later SYNC,
    #: before its TICK_DONE)
    delay_s: Annotated[float, Field(ge=0, le=1)] = 0.0
    #: with delay_s: each sensor frame is delayed with this probability (1: every one)
    delay_probability: Annotated[float, Field(ge=0, le=1)] = 1.0
    #: a sensor frame is damaged with this probability: a byte changed (serial), a wrong
    #: DLC (CAN)
    corrupt_probability: Annotated[float, Field(ge=0, le=1)] = 0.0
    #: each command frame (ARM_CMD, FINGER_CMD) is lost on its way to the board with this
    #: probability: the board never sees it (no drive, no watchdog feed, LAST_CMD_COUNTER
    #: left behind)
    command_drop_probability: Annotated[float, Field(ge=0, le=1)] = 0.0
    #: from this time on the boards are dead: no frames sent, commands ignored
    stop_after_s: NonNeg | None = None
    #: CAN only: error_frame_count error frames (protocol violation) at this time
    error_frames_at_s: NonNeg | None = None
    error_frame_count: Annotated[int, Field(ge=1, le=1000)] = 5
    #: CAN only: a bus-off error frame at this time; bus_off_s of silence (nothing sent,
    #: commands ignored; lock-step: whole ticks), then a "controller restarted" error
    #: frame
    bus_off_at_s: NonNeg | None = None
    bus_off_s: Annotated[float, Field(ge=0, le=60)] = 0.0
    #: from this time on the board repeats its last ENCODER / STRAIN frame (old counter)
    freeze_arm_after_s: NonNeg | None = None
    freeze_finger_after_s: NonNeg | None = None
    #: a board's command range (V) narrower than the protocol's (±10 V arm, ±0.3 V finger):
    #: a command beyond it is rejected (output 0 V, CMD_OUT_OF_RANGE latched until
    #: CLEAR_FAULTS), as by a board of another build than limits.*_voltage_v expects
    arm_range_v: Annotated[float, Field(gt=0, le=10)] | None = None
    finger_range_v: Annotated[float, Field(gt=0, le=0.3)] | None = None
    #: from board_fault_at_s on, board_fault_board reports a fault of its own, output 0 V:
    #: overtemp (latched: CLEAR_FAULTS clears it once its cause is gone), supply_fault or
    #: amp_fault (shown while their cause lasts; CLEAR_FAULTS does not clear them)
    board_fault: Literal["overtemp", "supply_fault", "amp_fault"] | None = None
    board_fault_at_s: NonNeg = 0.0
    #: how long its cause lasts (none: for good, until the board's power is cycled)
    board_fault_s: NonNeg | None = None
    board_fault_board: Literal["arm", "finger"] = "arm"
    seed: Annotated[int, Field(ge=0)] = 0


class EmulatorConfig(_Section):
    """`gripd emulate`: the arm and finger I/O boards in front of the simulated rig."""

    #: lockstep: the plant advances one period per SYNC (control metrics independent of
    #: host speed); wall_clock: the plant advances with real time
    mode: Literal["lockstep", "wall_clock"] = "lockstep"
    #: no valid command for this long -> the board zeroes its output (docs/protocol.md),
    #: on the emulator's clock: plant time in lock-step, real time in wall-clock mode
    watchdog_s: Annotated[float, Field(gt=0, le=10)] = 0.020
    #: lock-step only: the same watchdog in real time, a backstop for a host that stopped
    #: sending SYNC altogether (plant time stands still then); default 30 s, generous so
    #: that a slow host's pauses never trip it
    wall_watchdog_s: Annotated[float, Field(gt=0, le=60)] | None = None
    #: *_STATUS heartbeat period (lock-step: plant time, the first one answers the first
    #: SYNC); a change of FAULTS is sent at once
    status_period_s: Annotated[float, Field(gt=0, le=10)] = 0.050
    #: the arm angle of the encoder's index pulse: ENCODER says NOT_HOMED until the arm
    #: has been there (on or across it) since the emulator started; the default lies on
    #: the paper cycle's move (0 -> 1.3 rad), so a cycle homes the encoder early in its
    #: move; set it to sim.arm.initial_position_rad to start homed
    index_rad: float = 0.1
    faults: EmulatorFaults = EmulatorFaults()


class RecordingConfig(_Section):
    """The MCAP recording of `gripd run` (docs/recording.md)."""

    enabled: bool = True
    #: `gripd run` without --out writes gripd-<UTC time>.mcap (split: gripd-<UTC time>-NNNN.mcap)
    #: here; with --out DIR: DIR/recording.mcap (split: DIR/recording-NNNN.mcap)
    dir: str = "out/run"
    #: start the next file once this one holds this many MB on disk (checked after each
    #: batch of ticks, so a file ends at most one chunk, ~64 kB, over); none: no size limit
    split_mb: Annotated[float, Field(ge=1, le=1 << 20)] | None = None
    #: start the next file after this much control time; none: no time limit
    split_s: Annotated[float, Field(ge=1, le=7 * 86400)] | None = None
    #: one file per grasp cycle: a new file when a cycle starts (its move_to_object step)
    #: and when it ends (done, fault, cancelled), so idle time between cycles has its own
    split_per_cycle: bool = False
    #: retention: once a file is finished, delete the oldest finished files of this folder
    #: (same name prefix) beyond this many, or beyond this total size; none: keep all
    keep_files: Annotated[int, Field(ge=1, le=1_000_000)] | None = None
    keep_mb: Annotated[float, Field(ge=1, le=1 << 30)] | None = None
    #: free-space guard: with less than this free on the recording's file system the
    #: recording stops (its file finished and readable, a `recording_stopped_low_disk`
    #: event) and the loop goes on; checked when a file opens and every second
    min_free_mb: Annotated[float, Field(ge=0, le=1 << 30)] = 200.0
    #: below this free space (checked every 5 s) the warning disk_low, so an operator
    #: hears of it before the recording stops at min_free_mb
    warn_free_mb: Annotated[float, Field(ge=0, le=1 << 30)] = 1024.0
    #: the black box (docs/recording.md): on every fault episode, this much control time
    #: before the fault and blackbox_after_s after it into a file of its own, whether or
    #: not the recording is on; 0 turns it off
    blackbox_s: Annotated[float, Field(ge=0, le=600)] = 5.0
    blackbox_after_s: Annotated[float, Field(ge=0, le=60)] = 1.0
    #: where the black-box files go; default: the recording's folder (--out DIR, else
    #: dir) + /blackbox
    blackbox_dir: str | None = None
    #: delete the oldest black-box files of the folder beyond this many
    blackbox_keep_files: Annotated[int, Field(ge=1, le=1_000_000)] = 100

    @property
    def splits(self) -> bool:
        """Whether this recording can have more than one file (and so numbered names)."""
        return self.split_mb is not None or self.split_s is not None or self.split_per_cycle


class FoxgloveConfig(_Section):
    """The live Foxglove WebSocket view (docs/recording.md); served by the I/O process."""

    enabled: bool = False
    #: host:port to listen on ([::1]:8765 for IPv6; port 0 picks a free one). The Foxglove
    #: WebSocket protocol has no authentication: anyone who reaches it sees the rig's data
    listen: Annotated[str, Field(pattern=r"^(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9.-]+):[0-9]{1,5}$")] = (
        "127.0.0.1:8765"
    )
    #: listening on an address other than loopback must be asked for explicitly
    allow_remote: bool = False
    #: messages queued per client before the oldest is dropped (a slow client loses data,
    #: it never slows the daemon); 4096 ticks is ~8 s
    backlog_messages: Annotated[int, Field(ge=16, le=1 << 20)] = 4096

    @property
    def host(self) -> str:
        return self.listen.rpartition(":")[0].strip("[]")

    @property
    def port(self) -> int:
        return int(self.listen.rpartition(":")[2])

    @model_validator(mode="after")
    def _loopback(self) -> FoxgloveConfig:
        if self.port > 65535:
            raise ValueError(f"listen: port {self.port} is not a port (0-65535)")
        if self.enabled and not self.allow_remote and self.host not in _LOOPBACK_HOSTS:
            raise ValueError(
                f"listen: {self.host} is not a loopback address; the Foxglove WebSocket has no "
                "authentication: set allow_remote: true to serve it beyond this host"
            )
        return self


_LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")


class LiveConfig(_Section):
    """Live views of the running rig other than the Zenoh API."""

    foxglove: FoxgloveConfig = FoxgloveConfig()


#: a Zenoh user name (the dictionary file separates user and password with ':')
UserName = Annotated[str, Field(pattern=r"^[A-Za-z0-9_.@-]{1,64}$")]
#: a Zenoh endpoint, <protocol>/<address>, e.g. tcp/127.0.0.1:7447 or tls/localhost:7448
Endpoint = Annotated[str, Field(pattern=r"^[a-z][a-z0-9-]*/\S+$")]


class ApiAuthConfig(_Section):
    """Zenoh user/password authentication and the roles of the users (docs/api.md)."""

    #: refuse sessions that do not authenticate (the default rig requires it); false turns
    #: authentication and access control off: anyone who reaches the endpoint may command
    required: bool = True
    #: Zenoh's dictionary file: one `user:password` per line (a secret: mode 0600)
    users_file: str | None = None
    #: users allowed to send commands that change the rig; another daemon or router that
    #: connects to this one authenticates as one of these
    operators: list[UserName] = ["operator"]
    #: users allowed to read state, telemetry, events, status, faults and config only
    viewers: list[UserName] = ["viewer"]
    #: this daemon's own account when it connects (api.connect) to a daemon or router
    #: that requires authentication; the password is read from password_file
    user: UserName | None = None
    password_file: str | None = None

    @model_validator(mode="after")
    def _consistent(self) -> ApiAuthConfig:
        both = sorted(set(self.operators) & set(self.viewers))
        if both:
            raise ValueError(f"users both operator and viewer: {', '.join(both)}")
        if (self.user is None) != (self.password_file is None):
            raise ValueError("user and password_file go together")
        return self


class ApiTlsConfig(_Section):
    """TLS for the tls/ endpoints (listen and connect), PEM files."""

    enabled: bool = False
    #: the CA that signed the peers' certificates (clients' when require_client_cert)
    ca_file: str | None = None
    #: this daemon's certificate and private key (the key is a secret: mode 0600)
    cert_file: str | None = None
    key_file: str | None = None
    #: mutual TLS: clients must present a certificate signed by ca_file
    require_client_cert: bool = True

    @model_validator(mode="after")
    def _files(self) -> ApiTlsConfig:
        if self.enabled:
            missing = [k for k in ("ca_file", "cert_file", "key_file") if getattr(self, k) is None]
            if missing:
                raise ValueError(f"enabled TLS needs {', '.join(missing)}")
        return self


class ApiConfig(_Section):
    """The Zenoh API (docs/api.md); served by the I/O process of `gripd run`."""

    enabled: bool = True
    mode: Literal["peer", "client"] = "peer"
    #: endpoints this daemon listens on (a client listens on none)
    listen: list[Endpoint] = ["tcp/127.0.0.1:7447"]
    #: endpoints this daemon connects to (other daemons, a router)
    connect: list[Endpoint] = []
    multicast_scouting: bool = False
    #: Zenoh transport lease, announced to every node this daemon links with: they drop
    #: the link when they hear nothing from it for this long, so a hung daemon (or host)
    #: leaves their view (liveliness, routing) then, and so does one whose I/O process
    #: waits that long for a CPU, its clients' queries in flight lost (docs/api.md, "The
    #: lease cuts both ways": 2 s rides out the stalls of a busy host)
    lease_s: Annotated[float, Field(ge=0.1, le=60)] = 2.0
    state_rate_hz: Annotated[float, Field(gt=0, le=1000)] = 50.0
    telemetry_batch_ticks: Annotated[int, Field(ge=1, le=1000)] = 25
    #: request payloads larger than this get a `too_large` reply (up to the Zenoh message
    #: limit, gripd.api.zconfig.MAX_MESSAGE_BYTES, beyond which Zenoh drops them unanswered)
    max_payload_bytes: Annotated[int, Field(ge=256, le=1 << 17)] = 65536
    #: Zenoh sessions (clients, peers, routers) the daemon keeps at once; one more is
    #: refused when it opens. Bounds what clients together can make the daemon hold
    max_sessions: Annotated[int, Field(ge=1, le=256)] = 32
    #: a command the control thread has not answered by then gets a `timeout` reply
    #: (a tare gets its own duration on top)
    command_timeout_s: Annotated[float, Field(gt=0, le=60)] = 2.0
    auth: ApiAuthConfig = ApiAuthConfig()
    tls: ApiTlsConfig = ApiTlsConfig()

    @model_validator(mode="after")
    def _endpoints(self) -> ApiConfig:
        if self.mode == "client" and self.listen:
            raise ValueError("a client does not listen: set listen to [] or mode to peer")
        if self.mode == "client" and not self.connect:
            raise ValueError("a client needs at least one connect endpoint")
        uses_tls = any(e.startswith("tls/") for e in (*self.listen, *self.connect))
        if uses_tls and not self.tls.enabled:
            raise ValueError("tls/ endpoints need tls.enabled with its files")
        if self.tls.enabled and not uses_tls:
            raise ValueError("tls.enabled but no tls/ endpoint in listen or connect")
        return self


class RouterSection(_Section):
    """`gripd router`: a Zenoh router between rigs and clients (docs/api.md, "A fleet")."""

    #: endpoints the router listens on (rigs and clients connect here)
    listen: Annotated[list[Endpoint], Field(min_length=1)] = ["tcp/127.0.0.1:7446"]
    #: the lease the router announces: its rigs and clients drop their link to a router
    #: they hear nothing from for this long (a rig that hangs goes after its own
    #: api.lease_s: each side is held to the lease it announced)
    lease_s: Annotated[float, Field(ge=0.1, le=60)] = 2.0
    #: the same users file and roles as a daemon's api.auth: the router enforces them
    #: for every rig behind it (a rig connects as one of the operators)
    auth: ApiAuthConfig = ApiAuthConfig()

    @model_validator(mode="after")
    def _plain(self) -> RouterSection:
        if any(e.startswith("tls/") for e in self.listen):
            raise ValueError("tls/ endpoints are not supported by gripd router (use tcp/)")
        if self.auth.required and self.auth.users_file is None:
            raise ValueError("auth.users_file: required while auth.required is true")
        return self


class RouterConfig(_Section):
    """A router's YAML file: one ``router`` section."""

    router: RouterSection


class Config(_Section):
    """A whole rig."""

    rig: RigConfig = RigConfig()
    model: ModelConfig = ModelConfig()
    controller: ControllerConfig = ControllerConfig()
    limits: LimitsConfig = LimitsConfig()
    sequence: SequenceConfig = SequenceConfig()
    safety: SafetyConfig = SafetyConfig()
    loop: LoopConfig = LoopConfig()
    hardware: HardwareConfig = HardwareConfig()
    sim: SimConfig = SimConfig()
    driver: DriverConfig = SimDriverConfig()
    recording: RecordingConfig = RecordingConfig()
    live: LiveConfig = LiveConfig()
    emulator: EmulatorConfig = EmulatorConfig()
    api: ApiConfig = ApiConfig()

    @property
    def wall_period_s(self) -> float:
        return self.loop.wall_period_s or self.rig.period_s

    @model_validator(mode="after")
    def _ring_outlasts_a_stall(self) -> Config:
        # the stall is checked every 0.1 s: half a second of margin
        held_s = self.loop.ring_ticks * self.wall_period_s
        if held_s < self.loop.io_stall_s + 0.5:
            raise ValueError(
                f"loop.ring_ticks holds {held_s:g} s of ticks, less than "
                f"loop.io_stall_s ({self.loop.io_stall_s:g} s) + 0.5 s: rows would be lost "
                "before a stalled I/O process is noticed"
            )
        return self


# --------------------------------------------------------------------------- loading

_M = TypeVar("_M", bound=BaseModel)


class _UniqueKeyLoader(yaml.SafeLoader):
    """A safe loader that refuses duplicate mapping keys (PyYAML keeps the last silently)."""


def _construct_mapping(loader: _UniqueKeyLoader, node: yaml.MappingNode) -> dict[Any, Any]:
    loader.flatten_mapping(node)
    out: dict[Any, Any] = {}
    for key_node, value_node in node.value:
        key = loader.construct_object(key_node)
        mark = key_node.start_mark
        if not isinstance(key, Hashable):
            raise yaml.constructor.ConstructorError(
                None, None, f"a key must be a plain value (line {mark.line + 1})", mark
            )
        if key in out:
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {key!r} (line {mark.line + 1})", mark
            )
        out[key] = loader.construct_object(value_node)
    return out


_UniqueKeyLoader.add_constructor(
    yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG,
    _construct_mapping,
)
# YAML 1.1 reads `1e-4` and `200.0e9` (no dot, or no exponent sign) as strings; read them
# as the numbers everybody means (YAML 1.2 does)
_UniqueKeyLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"),
    list("-+0123456789."),
)

#: what a YAML constructor may raise besides YAMLError: an impossible date such as
#: 2020-13-01 (ValueError), a nesting too deep for the recursive composer
_CONSTRUCT_ERRORS = (yaml.YAMLError, ValueError, RecursionError)


def _parse_yaml(text: str, source: str) -> Any:
    try:
        return yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506 - a SafeLoader subclass
    except _CONSTRUCT_ERRORS as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise ConfigError([f"{where}invalid YAML: {problem}"], source) from None


def parse_override(item: str) -> tuple[list[str], Any]:
    """Split ``a.b.c=value`` into its path and its value (parsed as a YAML scalar)."""
    key, sep, raw = item.partition("=")
    path = key.strip().split(".")
    if not sep or not key.strip() or any(not p for p in path):
        raise ConfigError([f"--set {item!r}: expected key.path=value"])
    try:
        value = yaml.load(raw, Loader=_UniqueKeyLoader)  # noqa: S506
    except _CONSTRUCT_ERRORS:
        value = raw
    return path, value


def apply_overrides(data: dict[str, Any], overrides: Iterable[str]) -> dict[str, Any]:
    """Return a copy of ``data`` with every ``key.path=value`` applied."""
    out = _deep_copy(data)
    problems: list[str] = []
    for item in overrides:
        try:
            path, value = parse_override(item)
        except ConfigError as exc:
            problems.extend(exc.problems)
            continue
        node: dict[str, Any] = out
        for i, part in enumerate(path[:-1]):
            child = node.get(part)
            if child is None:
                child = node[part] = {}
            if not isinstance(child, dict):
                where = ".".join(path[: i + 1])
                problems.append(f"--set {item!r}: {where} is not a section")
                break
            node = child
        else:
            node[path[-1]] = value
    if problems:
        raise ConfigError(problems)
    return out


def _deep_copy(data: Mapping[str, Any]) -> dict[str, Any]:
    return {k: _deep_copy(v) if isinstance(v, Mapping) else v for k, v in data.items()}


def _describe(err: Mapping[str, Any]) -> str:
    kind = err["type"]
    ctx = err.get("ctx") or {}
    if kind == "extra_forbidden":
        return "unknown key"
    if kind == "missing":
        return "required"
    if kind == "finite_number":
        return "must be a finite number"
    if kind in ("greater_than", "greater_than_equal", "less_than", "less_than_equal"):
        op = {
            "greater_than": ">",
            "greater_than_equal": ">=",
            "less_than": "<",
            "less_than_equal": "<=",
        }[kind]
        bound = next(iter(ctx.values()))
        return f"must be {op} {bound:g}" if isinstance(bound, float) else f"must be {op} {bound}"
    if kind in ("float_type", "float_parsing"):
        return f"must be a number, got {err.get('input')!r}"
    if kind in ("int_type", "int_parsing", "int_from_float"):
        return f"must be an integer, got {err.get('input')!r}"
    if kind in ("string_type", "str_type"):
        return f"must be a string, got {err.get('input')!r}"
    if kind in ("bool_type", "bool_parsing"):
        return f"must be true or false, got {err.get('input')!r}"
    if kind in ("model_type", "model_attributes_type", "dict_type"):
        return "must be a section (a mapping of keys)"
    if kind == "union_tag_invalid":
        return f"unknown kind {ctx.get('tag')!r} (known: {ctx.get('expected_tags')})"
    if kind == "union_tag_not_found":
        return "needs a 'kind'"
    if kind == "literal_error":
        return f"must be one of {ctx.get('expected')}, got {err.get('input')!r}"
    if kind == "string_pattern_mismatch":
        return f"must match {ctx.get('pattern')}"
    msg = str(err.get("msg", kind))
    return msg.removeprefix("Value error, ")


def _loc(err: Mapping[str, Any], data: Mapping[str, Any]) -> str:
    parts: list[str] = []
    node: Any = data
    for part in err["loc"]:
        # a discriminated union puts its tag (e.g. "socketcan") into the location: skip it
        if isinstance(node, Mapping) and part not in node and part == node.get("kind"):
            continue
        parts.append(str(part))
        node = node.get(part) if isinstance(node, Mapping) else None
    if err["type"] == "union_tag_invalid":
        parts.append("kind")  # the bad value is the tag itself
    return ".".join(parts) if parts else "(top level)"


def validate(data: Any, source: str = "", schema: type[_M] | None = None) -> _M:
    """Validate a parsed document (a rig's Config by default); raise ConfigError listing
    every problem."""
    model: Any = Config if schema is None else schema
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise ConfigError(["(top level): must be a mapping of sections"], source)
    try:
        return model.model_validate(data)  # type: ignore[no-any-return]
    except ValidationError as exc:
        problems = [f"{_loc(e, data)}: {_describe(e)}" for e in exc.errors()]
        raise ConfigError(problems, source) from None


Source = str | os.PathLike[str]


def _read(path: Source) -> dict[str, Any]:
    source = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError([f"cannot read: {exc.strerror or exc}"], source) from None
    except UnicodeDecodeError:
        raise ConfigError(["not a UTF-8 text file"], source) from None
    data = _parse_yaml(text, source)
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(["(top level): must be a mapping of sections"], source)
    return data


def merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """``over`` on top of ``base``: sections merge key by key, any other value replaces."""
    out = _deep_copy(base)
    for key, value in over.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = merge(out[key], value)
        else:
            out[key] = _deep_copy(value) if isinstance(value, Mapping) else value
    return out


def load(path: Source | Sequence[Source], overrides: Iterable[str] = ()) -> Config:
    """Load, override and validate a rig's config file (or several, layered)."""
    return load_as(Config, path, overrides)


def load_data(path: Source | Sequence[Source], overrides: Iterable[str] = ()) -> dict[str, Any]:
    """The files, layered in order (each over the ones before), then the overrides: the
    document :func:`load_as` validates (a campaign runs it with more overrides per trial)."""
    paths = [path] if isinstance(path, str | os.PathLike) else list(path)
    source = " + ".join(str(p) for p in paths)
    data: dict[str, Any] = {}
    for p in paths:
        data = merge(data, _read(p))
    try:
        return apply_overrides(data, overrides)
    except ConfigError as exc:
        raise ConfigError(exc.problems, source) from None


def load_as(schema: type[_M], path: Source | Sequence[Source], overrides: Iterable[str] = ()) -> _M:
    """Load, override and validate a YAML file against ``schema`` (Config, RouterConfig).

    Several files are layered in order, each over the ones before (e.g. the rig's file,
    then the fragment `gripd identify` wrote); ``--set`` overrides come last.
    """
    paths = [path] if isinstance(path, str | os.PathLike) else list(path)
    return validate(load_data(paths, overrides), " + ".join(str(p) for p in paths), schema)


def config_hash(cfg: BaseModel) -> str:
    """12 hex digits of the SHA-256 of a resolved config (canonical JSON): which config
    a result came from."""
    import hashlib
    import json

    text = json.dumps(cfg.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def dump(cfg: Config) -> str:
    """The resolved config (defaults filled in) as YAML."""
    return yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False)
