"""KKS-style plant tags of the simulated unit, their export units and historian deadbands.

KKS (Kraftwerk-Kennzeichensystem) reads ``10 HAH 50 CT 001``: unit/block 1, system 0
(``10``), system code (``HAH`` HP superheater, ``LAE`` HP spray water, ``LBA`` main steam,
``MBR`` GT exhaust, ``MKA`` generator), subsystem number, component code (``CT``
temperature, ``CF`` flow, ``CP`` pressure, ``CE`` electrical quantity, ``AA`` valve, ``DT``
temperature control loop) and sequence number.

| signal | tag | export unit | what |
|---|---|---|---|
| T_sh_out | 10HAH50CT001 | degC | HP final SH outlet steam temperature |
| T_dsh_out | 10HAH40CT001 | degC | HP desuperheater outlet steam temperature |
| T_dsh_in | 10HAH30CT001 | degC | HP desuperheater inlet (primary SH outlet) temperature |
| T_spray | 10LAE50CT001 | degC | HP spray-water temperature |
| m_steam | 10LBA10CF001 | t/h | HP main steam flow |
| u_cmd | 10LAE50AA001 | % | HP spray valve demand (100 % = 10 kg/s) |
| m_spray | 10LAE50CF001 | t/h | HP spray-water flow |
| T_gt | 10MBR10CT001 | degC | GT exhaust temperature (average) |
| P_gt | 10MKA01CE001 | MW | GT active power |
| T_sp | 10HAH50DT001 | degC | SH outlet temperature setpoint (DCS) |
| p_steam | 10LBA10CP001 | MPa | HP main steam pressure |

Units are those a plant exports, not all canonical: flows in t/h, the valve demand in % of
travel, pressure in MPa; the tag map written beside each export tells the reader.
"""

from __future__ import annotations

from dataclasses import dataclass

from pipeline.scenarios.compress import Deadband


@dataclass(frozen=True)
class TagSpec:
    """One exported tag."""

    signal: str  # canonical signal (pipeline.signals)
    tag: str  # KKS tag name
    unit: str  # export unit (tag-map unit string)
    factor: float  # export value = canonical value * factor
    decimals: int  # digits after the point in the export
    deadband: Deadband  # exception/compression settings in export units
    description: str  # what the tag measures
    full_scale_kg_s: float | None = None  # for "%": kg/s at 100 %

    def deadband_canonical(self, deadband: Deadband | None = None) -> float:
        """Worst-case reconstruction error of the archive, in canonical units (``deadband``:
        other archive settings than the tag's own)."""
        db = deadband or self.deadband
        err = db.exc_dev if db.step else db.comp_dev + 2.0 * db.exc_dev
        return err / self.factor + 0.5 * 10.0**-self.decimals / self.factor


def _db(exc: float, comp: float, step: bool = False) -> Deadband:
    return Deadband(exc_dev=exc, comp_dev=comp, exc_max_s=60.0, comp_max_s=60.0, step=step)


TAGS: tuple[TagSpec, ...] = (
    TagSpec("T_sh_out", "10HAH50CT001", "degC", 1.0, 2, _db(0.1, 0.3),
            "HP final SH outlet steam temperature"),
    TagSpec("T_dsh_out", "10HAH40CT001", "degC", 1.0, 2, _db(0.2, 0.6),
            "HP desuperheater outlet steam temperature"),
    TagSpec("T_dsh_in", "10HAH30CT001", "degC", 1.0, 2, _db(0.15, 0.4),
            "HP desuperheater inlet (primary SH outlet) steam temperature"),
    TagSpec("T_spray", "10LAE50CT001", "degC", 1.0, 2, _db(0.3, 0.7),
            "HP spray-water temperature"),
    TagSpec("m_steam", "10LBA10CF001", "t/h", 3.6, 1, _db(1.0, 2.0),
            "HP main steam flow"),
    TagSpec("u_cmd", "10LAE50AA001", "%", 10.0, 2, _db(0.5, 0.0, step=True),
            "HP spray valve demand (DCS output, 100 % = 10 kg/s)", full_scale_kg_s=10.0),
    TagSpec("m_spray", "10LAE50CF001", "t/h", 3.6, 2, _db(0.1, 0.2),
            "HP spray-water flow"),
    TagSpec("T_gt", "10MBR10CT001", "degC", 1.0, 1, _db(0.8, 1.6),
            "GT exhaust temperature (average of the thermocouple rake)"),
    TagSpec("P_gt", "10MKA01CE001", "MW", 1.0, 2, _db(0.2, 0.4),
            "GT active power"),
    TagSpec("T_sp", "10HAH50DT001", "degC", 1.0, 1, _db(0.05, 0.0, step=True),
            "SH outlet temperature setpoint (DCS)"),
    TagSpec("p_steam", "10LBA10CP001", "MPa", 0.1, 3, _db(0.015, 0.03),
            "HP main steam pressure"),
)

TAG_BY_SIGNAL: dict[str, TagSpec] = {s.signal: s for s in TAGS}

# Digital-state texts a PI archive shows for bad values (Value column), Status "Bad".
DIGITAL_STATES: tuple[str, ...] = (
    "I/O Timeout",
    "Bad Input",
    "No Data",
    "Scan Off",
    "Calc Failed",
    "Bad",
)
