"""What a scenario is: input profiles, faults, and what a simulation of it returns."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

FAULT_KINDS = ("bad", "frozen", "spike", "gap")


@dataclass(frozen=True)
class SensorFault:
    """A historian-side measurement fault (the DCS itself keeps good values).

    kind: ``bad`` (digital-state text, Status Bad), ``frozen`` (value stuck, Status Good),
    ``spike`` (one sample off by ``magnitude``), ``gap`` (no rows for any tag).
    """

    kind: str  # one of FAULT_KINDS
    signals: tuple[str, ...]  # canonical signals affected; () for a gap (all tags)
    start_s: float  # start, seconds from the beginning of the run [s]
    duration_s: float = 0.0  # length [s]; one sample for a spike
    text: str = ""  # digital-state text of a "bad" fault, e.g. "I/O Timeout"
    magnitude: float = 0.0  # spike size in canonical units

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"unknown sensor fault kind {self.kind!r}")


@dataclass(frozen=True)
class ScenarioSpec:
    """Everything that defines one run, as arrays on the 1 s tick grid."""

    name: str  # scenario name
    seed: int  # seed it was built with
    hours: float  # length [h]
    start_ns: int  # UTC ns of the first tick
    period_s: float  # tick [s]
    P_gt: NDArray[np.float64]  # (n,) GT load [MW]
    T_sp: NDArray[np.float64]  # (n,) SH outlet setpoint [degC]
    leak_kg_s: NDArray[np.float64]  # (n,) true leak [kg/s]
    faults: tuple[SensorFault, ...] = ()  # historian-side sensor faults
    description: str = ""  # one line
    notes: dict[str, float] = field(default_factory=dict)  # seeded choices (leak size, ...)
    # (n,) true offset of the spray flow meter (reading minus the water through it) [kg/s];
    # None = a healthy meter (and no meter_offset_kg_s column in the truth file)
    meter_offset_kg_s: NDArray[np.float64] | None = None

    @property
    def n(self) -> int:
        return len(self.P_gt)


# Columns of FILE.truth.csv after t_ns (docs/internals.md), all float.
TRUTH_COLUMNS: tuple[str, ...] = (
    "T_sh_out",  # true SH outlet temperature x1 [degC]
    "T_dsh_out",  # true DSH outlet temperature x2 [degC]
    "leak_kg_s",  # true leak [kg/s]
    "valve_flow_kg_s",  # flow through the valve from its opening, leak excluded [kg/s]
    "spray_kg_s",  # total water into the DSH, valve flow + leak [kg/s]
    "u_cmd_kg_s",  # DCS spray demand [kg/s]
    "T_gt",  # GT exhaust temperature [degC]
    "P_gt",  # GT load [MW]
    "m_steam",  # steam flow into the DSH [kg/s]
    "T_dsh_in",  # DSH inlet temperature [degC]
    "T_spray",  # spray-water temperature [degC]
    "T_sp",  # SH outlet setpoint [degC]
    "T_dsh_sp",  # DSH-outlet setpoint from the DCS master loop [degC]
    "valve_pos_kg_s",  # valve actuator position, in demand units [kg/s]
    "m_gas_kg_s",  # GT exhaust gas flow [kg/s]
    "p_steam",  # HP steam pressure [bar]
)

# Columns written after TRUTH_COLUMNS only when the run has them (then before sensor_fault).
OPTIONAL_TRUTH_COLUMNS: tuple[str, ...] = (
    "meter_offset_kg_s",  # true spray flow meter offset, reading minus true flow [kg/s]
)


@dataclass
class SimResult:
    """A simulated run: true values, the measurements as sensors gave them, DCS internals.

    All arrays are (n,) on the tick grid ``t_ns``. ``truth`` holds TRUTH_COLUMNS and those
    of OPTIONAL_TRUTH_COLUMNS the run has. ``measured`` holds every canonical signal the
    export writes (noise, sensor lags and a meter offset included, historian faults not:
    those are applied by the writer from ``spec.faults``).
    """

    spec: ScenarioSpec
    t_ns: NDArray[np.int64]  # (n,) UTC ns
    truth: dict[str, NDArray[np.float64]]  # TRUTH_COLUMNS (+ optional ones) -> (n,)
    measured: dict[str, NDArray[np.float64]]  # canonical signal -> (n,)
    dcs: dict[str, NDArray[np.float64]]  # p, i, saturated (0/1), tracking (0/1) -> (n,)

    @property
    def n(self) -> int:
        return len(self.t_ns)
