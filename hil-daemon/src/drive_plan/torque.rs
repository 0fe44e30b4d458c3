//! Units and torque: the torque scale (0x6076), the torque limit (0x6072), the velocity
//! unit, and a target torque of zero before anything can enable the power stage.

use super::*;

/// The torque scale: 0x6076 motor rated torque in the unit of the drive's maker (the
/// makers table: maxon's is uNm), cross-checked with rated current times torque constant
/// where the drive has both; else the config's.
pub(super) fn torque_scale(input: &PlanInput<'_>, facts: &DriveFacts, p: &mut Plan) {
    let set = input.drive_keys.contains("rated_torque_mnm");
    match (facts.has(index::RATED_TORQUE, 0), facts.value(index::RATED_TORQUE, 0)) {
        (true, Some(0)) if !facts.from_drive => p.warnings.push(
            "0x6076 motor rated torque is 0 in the EDS (set when the motor is commissioned): read from the drive at bring-up, which stops if it is still 0"
                .into(),
        ),
        (true, Some(0)) => p.missing.push(
            "0x6076 motor rated torque reads 0: the drive's motor data is not set (commission it with the maker's tool)"
                .into(),
        ),
        (true, Some(v)) => rated_torque_of_drive(input, facts, v, p),
        (true, None) => p
            .warnings
            .push("0x6076 has no value in the EDS: read from the drive at bring-up".into()),
        (false, _) if set => p.fallbacks.push(format!(
            "no 0x6076 motor rated torque: drive.rated_torque_mnm = {} mNm is the scale of 0x6071/0x6077",
            input.drive.rated_torque_mnm
        )),
        (false, _) => p.missing.push(
            "no 0x6076 motor rated torque: set drive.rated_torque_mnm to the torque [mNm] the drive's per-mille torque refers to (the motor's rated torque: its datasheet, or the drive's motor data)"
                .into(),
        ),
    }
}

/// 0x6076 = `raw` in the maker's unit: the scale, unless rated current times torque
/// constant disagrees (refused, or the config's key where it sets one).
fn rated_torque_of_drive(input: &PlanInput<'_>, facts: &DriveFacts, raw: i64, p: &mut Plan) {
    let maker = facts.maker();
    let unit = maker.rated_torque;
    let nm = raw as f64 * unit.nm_per_unit();
    let from = if maker.is_profile() {
        format!("0x6076 = {raw} {unit}")
    } else {
        format!("0x6076 = {raw} {unit}, {}'s unit", maker.name)
    };
    let set = input.drive_keys.contains("rated_torque_mnm");
    let config_nm = input.drive.rated_torque_nm();
    p.scaling.rated_torque_nm = nm;
    p.scaling.rated_torque_from = from.clone();
    if let Some((again, how)) = rated_torque_again(maker, facts)
        && (nm - again).abs() > RATED_TORQUE_TOLERANCE * again
    {
        let both = format!(
            "{from} = {} Nm, but {how} = {} Nm ({:+.1} %)",
            significant(nm),
            significant(again),
            (nm / again - 1.0) * 100.0
        );
        if set {
            (p.scaling.rated_torque_nm, p.scaling.rated_torque_from) =
                DriveScaling::configs(input.drive);
            p.warnings.push(format!(
                "{both}: drive.rated_torque_mnm = {} is the scale",
                input.drive.rated_torque_mnm
            ));
        } else {
            p.missing.push(format!(
                "{both}: the drive's motor data disagree; correct them on the drive, or set drive.rated_torque_mnm to the torque [mNm] its 1000 per mille is"
            ));
        }
        return;
    }
    if set && (nm - config_nm).abs() > 1e-9 * nm.max(config_nm) {
        p.warnings.push(format!(
            "{from} = {} mNm, drive.rated_torque_mnm = {}: the drive's value is the scale",
            significant(nm * 1000.0),
            input.drive.rated_torque_mnm
        ));
    }
}

/// How far 0x6076 may be from rated current times torque constant: rounding in the
/// maker's tool, and a datasheet's continuous against nominal current, stay inside.
const RATED_TORQUE_TOLERANCE: f64 = 0.03;

/// The rated torque a second time \[Nm\], from the maker's rated current (else CiA 402's
/// 0x6075 in mA) times its torque constant, with how it was had; `None` where the drive
/// lacks either or holds 0 (not commissioned).
fn rated_torque_again(maker: &Maker, facts: &DriveFacts) -> Option<(f64, String)> {
    let m = maker.motor_data?;
    let nonzero = |(i, s): (u16, u8)| facts.value(i, s).filter(|v| *v > 0);
    let (current_at, amperes) = match nonzero(m.rated_current) {
        Some(v) => (m.rated_current, v as f64 * m.amperes_per_unit),
        None => {
            let at = makers::PROFILE_RATED_CURRENT;
            (at, nonzero(at)? as f64 * 1e-3)
        }
    };
    let k = nonzero(m.torque_constant)? as f64 * m.nm_per_a_per_unit;
    let (ci, cs) = current_at;
    let (ki, ks) = m.torque_constant;
    Some((
        amperes * k,
        format!(
            "rated current 0x{ci:04X}:{cs:02} {} A x torque constant 0x{ki:04X}:{ks:02} {} Nm/A",
            significant(amperes),
            significant(k)
        ),
    ))
}

/// The torque limit: 0x6072 max torque (written where the config asks), or the
/// config's; a limit too low to move the paper's load is a warning.
pub(super) fn torque_limit(input: &PlanInput<'_>, facts: &DriveFacts, p: &mut Plan) {
    if facts.has(index::MAX_TORQUE, 0) {
        if let Some(v) = facts.value(index::MAX_TORQUE, 0) {
            p.scaling.max_torque_permille = v.clamp(0, i64::from(u16::MAX)) as u16;
        }
        if let Some(want) = input.drive.write_max_torque_permille {
            match facts.writable(index::MAX_TORQUE, 0) {
                Some(false) => p.warnings.push(format!(
                    "0x6072 max torque is read-only: the drive's limit stays, drive.write_max_torque_permille = {want} is not applied"
                )),
                _ => {
                    p.write( index::MAX_TORQUE, 0, Value::U16(want), "drive.write_max_torque_permille");
                    p.scaling.max_torque_permille = want;
                }
            }
        }
    } else if input.drive_keys.contains("max_torque_permille") {
        p.fallbacks.push(format!(
            "no 0x6072 max torque: drive.max_torque_permille = {} is the daemon's limit (the drive clamps by its own means)",
            input.drive.max_torque_permille
        ));
    } else {
        p.missing.push(
            "no 0x6072 max torque: set drive.max_torque_permille to the drive's torque limit [per mille of the rated torque] (the drive's manual: its output current limit over the motor's rated current, times 1000)"
                .into(),
        );
    }
    let rated_nm = p.scaling.rated_torque_nm;
    let max_nm = p.scaling.max_torque_nm();
    if p.missing.is_empty() && max_nm < 2.0 {
        p.warnings.push(format!(
            "the torque limit is {max_nm:.2} Nm ({} per mille of {} Nm): below about 2 Nm the paper's load (breakaway 1.5 Nm) barely moves; drive.write_max_torque_permille raises it",
            p.scaling.max_torque_permille,
            significant(rated_nm)
        ));
    }
}

/// Target torque 0 before anything can enable the power stage.
pub(super) fn target_torque(facts: &DriveFacts, p: &mut Plan) {
    if facts.has(index::TARGET_TORQUE, 0) {
        p.write(
            index::TARGET_TORQUE,
            0,
            Value::I16(0),
            "no stale torque at enable",
        );
    } else {
        p.missing
            .push("no 0x6071 target torque: not a cyclic synchronous torque drive".into());
    }
}

/// The velocity unit: the config's where it sets `drive.velocity_unit`, else the one the
/// drive reports in 0x60A9 (CiA 402's encoding: a power of ten, a position unit, a time
/// unit), else the config's factor. An SI unit is checked or written (0.001 of it where
/// 0x60A9 takes writes); a config that disagrees with the drive is a warning naming both.
/// A resolution coarse beside the Stribeck velocity is a warning.
pub(super) fn velocity(input: &PlanInput<'_>, facts: &DriveFacts, p: &mut Plan) {
    let drive_unit = facts
        .value(index::SI_UNIT_VELOCITY, 0)
        .map(|v| SiVelocityUnit::from_u32(v as u32));
    let set = ["velocity_unit", "velocity_units_per_rad_s"]
        .iter()
        .any(|k| input.drive_keys.contains(*k));
    let mut d = *input.drive;
    if !set && let Some(u) = drive_unit {
        match profile_unit(u) {
            Some(kind) => d.velocity_unit = kind,
            None => {
                if let Some(f) = u.units_per_rad_s() {
                    p.scaling.velocity_units_per_rad_s = f;
                    p.scaling.velocity_unit = format!("{u}, from 0x60A9");
                    return coarse(p);
                }
            }
        }
    }
    match d.velocity_unit {
        VelocityUnit::Factor | VelocityUnit::CountsPerS => {
            p.scaling.velocity_units_per_rad_s = d.velocity_scale();
            p.scaling.velocity_unit = format!(
                "{} units per rad/s (drive.velocity_unit)",
                d.velocity_scale()
            );
            if let Some(u) = drive_unit
                && let Some(f) = u.units_per_rad_s()
                && (f - d.velocity_scale()).abs() > 1e-9 * f
            {
                p.warnings.push(format!(
                    "0x60A9 SI unit velocity = {u} is {f} units per rad/s, drive.velocity_unit gives {}: the config's factor is used (remove the key to use the drive's)",
                    d.velocity_scale()
                ));
            }
        }
        VelocityUnit::Rpm | VelocityUnit::RadPerS if facts.has(index::SI_UNIT_VELOCITY, 0) => {
            si_velocity(&d, set, facts, drive_unit, p);
        }
        VelocityUnit::Rpm | VelocityUnit::RadPerS => {
            p.scaling.velocity_units_per_rad_s = d.velocity_scale();
            let u = d.si_velocity_unit(d.velocity_prefix.unwrap_or(0));
            p.scaling.velocity_unit = u.map_or_else(String::new, |u| u.to_string());
            p.fallbacks.push(format!(
                "no 0x60A9 SI unit velocity: 0x606C taken to be in {} (drive.velocity_unit), unchecked",
                p.scaling.velocity_unit
            ));
        }
    }
    coarse(p);
}

/// The config's unit kind an SI unit of 0x60A9 is: rpm or rad/s.
fn profile_unit(u: SiVelocityUnit) -> Option<VelocityUnit> {
    match (u.numerator, u.denominator) {
        (profile::UNIT_REVOLUTION, profile::UNIT_MINUTE) => Some(VelocityUnit::Rpm),
        (profile::UNIT_RADIAN, profile::UNIT_SECOND) => Some(VelocityUnit::RadPerS),
        _ => None,
    }
}

/// An SI velocity unit on a drive with 0x60A9: written where it takes writes (the config's
/// prefix, else 0.001 of the unit), else the drive's prefix; a config key that disagrees
/// with a read-only 0x60A9 is the unit used, with a warning naming both.
fn si_velocity(
    d: &DriveConfig,
    set: bool,
    facts: &DriveFacts,
    drive_unit: Option<SiVelocityUnit>,
    p: &mut Plan,
) {
    let writable = facts.writable(index::SI_UNIT_VELOCITY, 0) != Some(false);
    let prefix = d
        .velocity_prefix
        .or(if writable {
            Some(-3)
        } else {
            drive_unit.map(|u| u.prefix)
        })
        .unwrap_or(0);
    let want = d.si_velocity_unit(prefix);
    let from = if set { "" } else { ", from 0x60A9" };
    match (want, drive_unit) {
        (Some(want), Some(have)) if want == have => {}
        (Some(want), have) if writable => {
            p.writes.push(PlannedWrite {
                index: index::SI_UNIT_VELOCITY,
                sub: 0,
                value: Value::U32(want.to_u32()),
                why: match have {
                    Some(h) => format!("velocity unit {want} instead of the drive's {h}"),
                    None => format!("velocity unit {want}"),
                },
            });
        }
        (Some(want), Some(have)) => p.warnings.push(format!(
            "0x60A9 SI unit velocity = {have} is read-only and not drive.velocity_unit/velocity_prefix ({want}): the config's unit is used (remove the keys to use the drive's)"
        )),
        _ => {}
    }
    p.scaling.velocity_units_per_rad_s = d.velocity_scale_with(prefix);
    p.scaling.velocity_unit = want.map_or_else(String::new, |u| format!("{u}{from}"));
}

/// The controller's velocity source, and a warning where one 0x606C unit is coarse.
fn coarse(p: &mut Plan) {
    if p.scaling.velocity_from_position {
        p.fallbacks.push(
            "drive.velocity_feedback = \"position\": the controller's velocity is the position difference over the cycle period"
                .into(),
        );
    } else if p.scaling.velocity_units_per_rad_s < 100.0 {
        p.warnings.push(format!(
            "velocity resolution {:.4} rad/s (one 0x606C unit) is coarse beside the paper's Stribeck velocity of 0.1 rad/s: consider drive.velocity_feedback = \"position\"",
            1.0 / p.scaling.velocity_units_per_rad_s
        ));
    }
}
