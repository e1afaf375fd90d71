//! Observations as the command-line tools take them.

/// Parses an observation written as comma-separated numbers (`0.1,-0.2,3e-2`), the form the
/// command-line tools take; NaN and infinity are refused, naming the position.
pub fn parse_observation(text: &str) -> Result<Vec<f32>, String> {
    text.split(',')
        .enumerate()
        .map(|(i, s)| {
            let v: f32 = s
                .trim()
                .parse()
                .map_err(|e| format!("--obs value {} ({s:?}) is not a number: {e}", i + 1))?;
            if v.is_finite() {
                Ok(v)
            } else {
                Err(format!(
                    "--obs value {} is {v}; observations must be finite",
                    i + 1
                ))
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn observations_parse_or_name_the_bad_value() {
        assert_eq!(parse_observation("0.5, -1,2e-1"), Ok(vec![0.5, -1.0, 0.2]));
        assert!(parse_observation("1,x").is_err_and(|e| e.contains("value 2")));
        assert!(parse_observation("1,nan").is_err_and(|e| e.contains("finite")));
        assert!(parse_observation("").is_err());
    }
}
