//! Which skill versions a head (or a dataset) made with one version of a skill still fits.
//!
//! Cargo's caret rule: a later patch of a 0.x skill (a later minor of a 1.x or later one)
//! fits what the earlier made. A skill's author bumps only the patch when every start the
//! earlier version handled is demonstrated and tested exactly as before (the change only
//! adds starts, e.g. flip 0.3.1 also flips an object standing on its end), and bumps the
//! minor for anything else, which makes every head trained on it stale.

/// Whether `loaded` (the plugin's version) can run a head trained, or use a dataset
/// recorded, with version `made` of the same skill. Versions that are not `MAJOR.MINOR.PATCH`
/// fit only themselves.
pub fn version_fits(made: &str, loaded: &str) -> bool {
    if made == loaded {
        return true;
    }
    let (Some(m), Some(l)) = (parse(made), parse(loaded)) else {
        return false;
    };
    if m[0] == 0 {
        l[0] == 0 && l[1] == m[1] && l[2] >= m[2]
    } else {
        l[0] == m[0] && (l[1], l[2]) >= (m[1], m[2])
    }
}

fn parse(v: &str) -> Option<[u64; 3]> {
    let mut parts = v.split('.').map(|p| p.parse::<u64>().ok());
    let out = [parts.next()??, parts.next()??, parts.next()??];
    parts.next().is_none().then_some(out)
}

#[cfg(test)]
mod tests {
    use super::version_fits;

    #[test]
    fn later_patches_fit_and_nothing_else_does() {
        assert!(version_fits("0.3.0", "0.3.0"));
        assert!(version_fits("0.3.0", "0.3.1"));
        assert!(
            !version_fits("0.3.1", "0.3.0"),
            "an earlier patch may lack a start"
        );
        assert!(!version_fits("0.3.0", "0.4.0"));
        assert!(version_fits("1.2.0", "1.3.0"));
        assert!(!version_fits("1.2.0", "2.0.0"));
        assert!(!version_fits("1.2.0", "1.1.9"));
        assert!(!version_fits("0.3", "0.3.1"));
        assert!(version_fits("dev", "dev"));
    }
}
