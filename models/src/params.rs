//! Loading model parameter sets from TOML files, with validation that names the file and field.
//!
//! Every parameter struct derives `Deserialize` with `deny_unknown_fields` (a misspelt field
//! is an error, not a silently ignored value), carries its unit in each field name
//! (`mass_crossbeam_kg`, `inductance1_h`) and implements [`ParamSet::validate`] with the
//! [`Checker`] helpers, so every error reads like
//! `gantry6.toml: field mass_crossbeam_kg must be > 0 (got -1)`.
//!
//! Fields missing from a file keep the seed's default (each struct is `#[serde(default)]`),
//! so a scenario may override only the values it changes.

use std::path::Path;

use serde::de::DeserializeOwned;
use serde::Serialize;

/// Why a parameter file could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum ParamsError {
    /// The file could not be read from disk.
    #[error("{file}: could not read the file: {source}")]
    Read {
        /// File as given by the caller.
        file: String,
        /// Underlying I/O error.
        #[source]
        source: std::io::Error,
    },
    /// The text is not valid TOML for this parameter set (syntax, wrong type or unknown field).
    #[error("{file}: {message}")]
    Parse {
        /// File as given by the caller.
        file: String,
        /// Parser message with the line and column, naming the offending field.
        message: String,
    },
    /// A field holds NaN or an infinity.
    #[error("{file}: field {field} must be finite (got {value})")]
    NotFinite {
        /// File as given by the caller.
        file: String,
        /// Field name as written in the file.
        field: String,
        /// Offending value.
        value: f64,
    },
    /// A field that must be strictly positive is zero or negative.
    #[error("{file}: field {field} must be > 0 (got {value})")]
    NotPositive {
        /// File as given by the caller.
        file: String,
        /// Field name as written in the file.
        field: String,
        /// Offending value.
        value: f64,
    },
    /// A field that must not be negative is negative.
    #[error("{file}: field {field} must be >= 0 (got {value})")]
    Negative {
        /// File as given by the caller.
        file: String,
        /// Field name as written in the file.
        field: String,
        /// Offending value.
        value: f64,
    },
    /// A field is outside the range allowed by the model or by other fields.
    #[error("{file}: field {field} must be {requirement} (got {value})")]
    OutOfRange {
        /// File as given by the caller.
        file: String,
        /// Field name as written in the file.
        field: String,
        /// The requirement in words, e.g. `< mass_crossbeam_kg (25)`.
        requirement: String,
        /// Offending value.
        value: f64,
    },
}

/// A parameter set that can be read from TOML and checked for physical sense.
pub trait ParamSet: DeserializeOwned {
    /// Checks every field; `file` names the source in error messages.
    fn validate(&self, file: &str) -> Result<(), ParamsError>;
}

/// Reads and validates a parameter set from a TOML file.
pub fn load_toml_file<P: ParamSet>(path: &Path) -> Result<P, ParamsError> {
    let file = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|source| ParamsError::Read {
        file: file.clone(),
        source,
    })?;
    parse_toml_str(&text, &file)
}

/// Parses and validates a parameter set from TOML text; `file` names the source in errors.
pub fn parse_toml_str<P: ParamSet>(text: &str, file: &str) -> Result<P, ParamsError> {
    let params: P = toml::from_str(text).map_err(|err| ParamsError::Parse {
        file: file.to_string(),
        message: describe_toml_error(text, &err),
    })?;
    params.validate(file)?;
    Ok(params)
}

/// One-line description of a TOML error with its line and column (the default `Display`
/// of `toml` spans several lines with a source excerpt, which does not fit a log line).
fn describe_toml_error(text: &str, err: &toml::de::Error) -> String {
    let message = err.message().trim().to_string();
    match err.span() {
        Some(span) => {
            let before = &text[..span.start.min(text.len())];
            let line = before.matches('\n').count() + 1;
            let column = before.len() - before.rfind('\n').map_or(0, |idx| idx + 1) + 1;
            format!("line {line}, column {column}: {message}")
        }
        None => message,
    }
}

/// `params` with each field named in `factors` multiplied by its factor (every element of
/// an array field), validated again; `origin` names the factors' source in errors (e.g.
/// `nominal.scale`). Used for a controller's nominal model (`[nominal]` of a scenario) and
/// for perturbed plants (`hil sweep`).
///
/// ```
/// use models::gantry6::Gantry6Params;
/// let factors: toml::Table = toml::from_str("mass_crossbeam_kg = 1.2").unwrap();
/// let heavier = models::params::scaled(&Gantry6Params::table1(), &factors, "scale").unwrap();
/// assert!((heavier.mass_crossbeam_kg - 30.0).abs() < 1e-12);
/// ```
pub fn scaled<P: ParamSet + Serialize>(
    params: &P,
    factors: &toml::Table,
    origin: &str,
) -> Result<P, ParamsError> {
    let parse_error = |message: String| ParamsError::Parse {
        file: origin.to_string(),
        message,
    };
    let mut table = toml::Table::try_from(params)
        .map_err(|e| parse_error(format!("cannot represent the parameters: {e}")))?;
    for (field, factor) in factors {
        let factor = factor
            .as_float()
            .or(factor.as_integer().map(|i| i as f64))
            .ok_or_else(|| parse_error(format!("factor of {field} must be a number")))?;
        if !table.contains_key(field) {
            let known: Vec<&str> = table.keys().map(String::as_str).collect();
            return Err(parse_error(format!(
                "unknown field `{field}`; fields: {}",
                known.join(", ")
            )));
        }
        let value = table.get_mut(field).expect("checked above");
        scale_value(value, factor).map_err(|()| {
            parse_error(format!("field {field} is not a number or array of numbers"))
        })?;
    }
    let scaled: P = toml::Value::Table(table)
        .try_into()
        .map_err(|e: toml::de::Error| parse_error(e.message().to_string()))?;
    scaled.validate(origin)?;
    Ok(scaled)
}

fn scale_value(value: &mut toml::Value, factor: f64) -> Result<(), ()> {
    match value {
        toml::Value::Float(v) => *v *= factor,
        toml::Value::Integer(v) => *value = toml::Value::Float(*v as f64 * factor),
        toml::Value::Array(items) => {
            for item in items {
                scale_value(item, factor)?;
            }
        }
        _ => return Err(()),
    }
    Ok(())
}

/// Field checks that produce [`ParamsError`]s naming the file; used by `validate` impls.
#[derive(Debug, Clone, Copy)]
pub struct Checker<'a> {
    file: &'a str,
}

impl<'a> Checker<'a> {
    /// A checker whose errors name `file`.
    pub fn new(file: &'a str) -> Self {
        Self { file }
    }

    /// Fails unless `value` is finite.
    pub fn finite(&self, field: &str, value: f64) -> Result<(), ParamsError> {
        if value.is_finite() {
            Ok(())
        } else {
            Err(ParamsError::NotFinite {
                file: self.file.to_string(),
                field: field.to_string(),
                value,
            })
        }
    }

    /// Fails unless `value` is finite and > 0.
    pub fn positive(&self, field: &str, value: f64) -> Result<(), ParamsError> {
        self.finite(field, value)?;
        if value > 0.0 {
            Ok(())
        } else {
            Err(ParamsError::NotPositive {
                file: self.file.to_string(),
                field: field.to_string(),
                value,
            })
        }
    }

    /// Fails unless `value` is finite and >= 0.
    pub fn non_negative(&self, field: &str, value: f64) -> Result<(), ParamsError> {
        self.finite(field, value)?;
        if value >= 0.0 {
            Ok(())
        } else {
            Err(ParamsError::Negative {
                file: self.file.to_string(),
                field: field.to_string(),
                value,
            })
        }
    }

    /// Fails unless `holds` is true; `requirement` says what was required, in words.
    pub fn require(
        &self,
        field: &str,
        value: f64,
        holds: bool,
        requirement: &str,
    ) -> Result<(), ParamsError> {
        self.finite(field, value)?;
        if holds {
            Ok(())
        } else {
            Err(ParamsError::OutOfRange {
                file: self.file.to_string(),
                field: field.to_string(),
                requirement: requirement.to_string(),
                value,
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Demo {
        mass_kg: f64,
        #[serde(default)]
        offset_m: f64,
    }

    impl ParamSet for Demo {
        fn validate(&self, file: &str) -> Result<(), ParamsError> {
            let check = Checker::new(file);
            check.positive("mass_kg", self.mass_kg)?;
            check.finite("offset_m", self.offset_m)
        }
    }

    #[test]
    fn negative_mass_error_names_file_field_and_value() {
        let err = parse_toml_str::<Demo>("mass_kg = -1.0\n", "demo.toml").unwrap_err();
        assert_eq!(
            err.to_string(),
            "demo.toml: field mass_kg must be > 0 (got -1)"
        );
    }

    #[test]
    fn nan_and_infinity_are_rejected() {
        let err = parse_toml_str::<Demo>("mass_kg = nan\n", "demo.toml").unwrap_err();
        assert!(
            matches!(err, ParamsError::NotFinite { ref field, .. } if field == "mass_kg"),
            "{err}"
        );
        let err =
            parse_toml_str::<Demo>("mass_kg = 1.0\noffset_m = -inf\n", "demo.toml").unwrap_err();
        assert!(
            matches!(err, ParamsError::NotFinite { ref field, .. } if field == "offset_m"),
            "{err}"
        );
    }

    #[test]
    fn unknown_field_is_rejected_with_its_name_and_line() {
        let err = parse_toml_str::<Demo>("mass_kg = 1.0\nmas_kg = 2.0\n", "demo.toml").unwrap_err();
        let text = err.to_string();
        assert!(text.starts_with("demo.toml: line 2"), "{text}");
        assert!(text.contains("mas_kg"), "{text}");
    }

    #[test]
    fn wrong_type_is_a_parse_error() {
        let err = parse_toml_str::<Demo>("mass_kg = \"heavy\"\n", "demo.toml").unwrap_err();
        assert!(matches!(err, ParamsError::Parse { .. }), "{err}");
    }

    #[test]
    fn missing_file_error_names_the_path() {
        let err = load_toml_file::<Demo>(Path::new("/nonexistent/demo.toml")).unwrap_err();
        assert!(
            err.to_string()
                .starts_with("/nonexistent/demo.toml: could not read"),
            "{err}"
        );
    }

    #[test]
    fn valid_file_loads() {
        let demo = parse_toml_str::<Demo>("mass_kg = 2.5\n", "demo.toml").unwrap();
        assert_eq!(demo.mass_kg, 2.5);
        assert_eq!(demo.offset_m, 0.0);
    }
}
