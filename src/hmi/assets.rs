//! The page and everything it loads, embedded in the binary: the HMI works
//! on a plant network with no Internet access, and what is served is what was
//! reviewed and built. uPlot (MIT, by Leon Sorokin) is vendored from npm,
//! package `uplot` 1.6.32, `dist/uPlot.iife.min.js` and `dist/uPlot.min.css`
//! unchanged, with its licence beside them (`assets/vendor/uplot/`).

/// The page.
pub const INDEX_HTML: &str = include_str!("assets/index.html");
/// The page's script (no inline script: the CSP forbids it).
pub const APP_JS: &str = include_str!("assets/app.js");
/// The page's style.
pub const APP_CSS: &str = include_str!("assets/app.css");
/// uPlot's script.
pub const UPLOT_JS: &str = include_str!("assets/vendor/uplot/uPlot.iife.min.js");
/// uPlot's style.
pub const UPLOT_CSS: &str = include_str!("assets/vendor/uplot/uPlot.min.css");
/// uPlot's licence (served too: the licence asks it to travel with the code).
pub const UPLOT_LICENSE: &str = include_str!("assets/vendor/uplot/LICENSE");

/// The asset named `name` under `/assets/`: `(content type, body)`.
pub fn get(name: &str) -> Option<(&'static str, &'static str)> {
    Some(match name {
        "app.js" => ("text/javascript; charset=utf-8", APP_JS),
        "app.css" => ("text/css; charset=utf-8", APP_CSS),
        "uPlot.iife.min.js" => ("text/javascript; charset=utf-8", UPLOT_JS),
        "uPlot.min.css" => ("text/css; charset=utf-8", UPLOT_CSS),
        "uPlot-LICENSE.txt" => ("text/plain; charset=utf-8", UPLOT_LICENSE),
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Everything the page loads is served from here: no `http(s)://` source,
    /// and every `/assets/` reference resolves.
    #[test]
    fn the_page_loads_only_embedded_assets() {
        for line in INDEX_HTML.lines() {
            for attr in ["src=\"", "href=\""] {
                if let Some(i) = line.find(attr) {
                    let rest = &line[i + attr.len()..];
                    let url = &rest[..rest.find('"').unwrap()];
                    assert!(!url.contains("://"), "external reference {url}");
                    if let Some(name) = url.strip_prefix("/assets/") {
                        assert!(get(name).is_some(), "{url} is not embedded");
                    }
                }
            }
        }
        assert!(
            !INDEX_HTML.contains("<script>"),
            "inline script (the CSP forbids it)"
        );
        assert!(UPLOT_JS.contains("uPlot"));
    }

    /// Every live value of the page is in an element with `data-field` named
    /// after the status field the script fills it from.
    #[test]
    fn the_live_fields_are_marked() {
        for f in [
            "state",
            "crank_hz",
            "crank_speed_rad_s",
            "peak_acc_g",
            "torque_nm",
            "residual_rad_s",
            "ticks",
            "overruns",
            "profile_name",
            "fault",
        ] {
            assert!(
                INDEX_HTML.contains(&format!("data-field=\"{f}\"")),
                "no data-field=\"{f}\""
            );
        }
    }
}
