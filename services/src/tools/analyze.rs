//! `uav-stack analyze`: the section-6 numbers for a configuration, for a
//! person or as JSON (keys of `tests/reference/case1-analysis.json` for the
//! quantities it shares).

use serde_json::{Value, json};
use uav_config::Config;
use uav_math::analysis::Section6;
use uav_math::attitude::AttitudeController;
use uav_math::lyapunov::lyapunov;
use uav_math::position::{PositionController, VirtualState};

use crate::error::CommandError;

/// Section 6 plus `V(0)` of the configured initial state.
pub struct Analysis {
    pub section6: Section6,
    pub v0: f64,
    pub eps: f64,
}

pub fn analyse(config: &Config) -> Result<Analysis, CommandError> {
    let s = Section6::compute(
        &config.vehicle(),
        &config.position_gains(),
        &config.attitude_gains(),
        &config.analysis_params(),
    )
    .ok_or_else(|| CommandError::Failed("the Lyapunov equation (21) has no solution".into()))?;
    let init = config.initial_state();
    let pos = PositionController::new(config.position_gains(), config.vehicle(), init.pos_m);
    let att = AttitudeController::new(config.attitude_gains(), &config.vehicle());
    let v0 = lyapunov(&s.p4, &pos, &att, &init, &VirtualState::at_rest(init.pos_m));
    Ok(Analysis {
        section6: s,
        v0,
        eps: config.attitude.eps,
    })
}

fn matrix_rows(m: &nalgebra::Matrix4<f64>) -> Value {
    json!(
        (0..4)
            .map(|i| (0..4).map(|j| m[(i, j)]).collect::<Vec<_>>())
            .collect::<Vec<_>>()
    )
}

/// The JSON document; reference keys first-class, our extras beside them.
pub fn to_json(a: &Analysis) -> Value {
    let s = &a.section6;
    json!({
        "A_hurwitz": s.a_hurwitz_routh,
        "A4": matrix_rows(&s.a4),
        "A_characteristic_polynomial": s.char_poly,
        "A_spectral_abscissa": s.a_spectral_abscissa,
        "P4": matrix_rows(&s.p4),
        "lyapunov_residual": s.lyapunov_residual,
        "P_eig_min": s.p_eig_min,
        "P_eig_max": s.p_eig_max,
        "a": s.a,
        "K1": s.k1,
        "K2": s.k2,
        "Tmin": s.t_min,
        "Tmax": s.t_max,
        "c": s.c,
        "s1": s.s1,
        "s2": s.s2,
        "s3": s.printed.s3,
        "b1": s.b1,
        "b2": s.b2,
        "b3": s.b3,
        "b4": s.printed.b4,
        "b5": s.printed.b5,
        "eps1_star": s.eps1_star,
        "A": s.printed.a_coef,
        "B": s.printed.b_coef,
        "C": s.printed.c_coef,
        "eps2_star": s.printed.eps2_star,
        "eps_star": s.printed.eps_star,
        "eps_star_numeric_sigma_PD": s.printed.eps_star_numeric,
        "s3_with_corrected_bound_40": s.corrected.s3,
        "eps2_star_with_corrected_bound_40": s.corrected.eps2_star,
        "eps_star_with_corrected_bound_40": s.corrected.eps_star,
        "eps_star_numeric_sigma_PD_with_corrected_bound_40": s.corrected.eps_star_numeric,
        "V0": a.v0,
        "V0_bound": s.v0_bound,
        "V0_within_bound_44": a.v0 < s.v0_bound,
        "l_lower_bound": s.l_lower_bound,
        "linear_stability_boundary_eps": s.linear_stability_boundary_eps,
        "eps": a.eps,
    })
}

/// The report for a person.
pub fn to_text(a: &Analysis, l: f64) -> String {
    let s = &a.section6;
    let yes = |b: bool| if b { "yes" } else { "no" };
    let boundary = s
        .linear_stability_boundary_eps
        .map_or("none below 1e3".to_string(), |e| format!("{e:.6}"));
    let mut out = String::new();
    let mut line = |k: &str, v: String| out.push_str(&format!("  {k:<44} {v}\n"));
    line(
        "A Hurwitz (Routh on det(sI - A4))",
        yes(s.a_hurwitz_routh).into(),
    );
    line(
        "spectral abscissa of A",
        format!("{:.6}", s.a_spectral_abscissa),
    );
    line(
        "Lyapunov residual |(A'P+PA)/2 + Q|",
        format!("{:.2e}", s.lyapunov_residual),
    );
    line(
        "lambda(P) min .. max",
        format!("{:.6} .. {:.6}", s.p_eig_min, s.p_eig_max),
    );
    line(
        "K1 = max(kx, k1), K2 = lambda_min(P)",
        format!("{:.6}, {:.6}", s.k1, s.k2),
    );
    line(
        "T_min, T_max (68)",
        format!("{:.4}, {:.4} N", s.t_min, s.t_max),
    );
    line("c = sqrt(eta)/2 (73)", format!("{:.6}", s.c));
    line(
        "s1, s2, s3 (49)-(50)",
        format!("{:.6}, {:.6}, {:.6}", s.s1, s.s2, s.printed.s3),
    );
    line(
        "b1 .. b5 (52)-(53)",
        format!(
            "{:.4}, {:.4}, {:.4}, {:.4}, {:.4}",
            s.b1, s.b2, s.b3, s.printed.b4, s.printed.b5
        ),
    );
    line("eps1* (57)", format!("{:.6e}", s.eps1_star));
    line(
        "A, B, C (59)-(61)",
        format!(
            "{:.6e}, {:.6e}, {:.6e}",
            s.printed.a_coef, s.printed.b_coef, s.printed.c_coef
        ),
    );
    line("eps2* (62)", format!("{:.6e}", s.printed.eps2_star));
    line("eps* = min (63)", format!("{:.6e}", s.printed.eps_star));
    line(
        "eps* from positivity of sigma (56)",
        format!("{:.6e}", s.printed.eps_star_numeric),
    );
    line(
        "eps* with corrected bound (40)",
        format!("{:.6e}  (s3 = {:.6})", s.corrected.eps_star, s.corrected.s3),
    );
    line("V(0) of the initial state (43)", format!("{:.6}", a.v0));
    line(
        "bound (44) on V(0)",
        format!(
            "{:.6}  (V(0) within: {})",
            s.v0_bound,
            yes(a.v0 < s.v0_bound)
        ),
    );
    line(
        "lower bound (45) on l",
        format!(
            "{:.6}  (l = {l}: {})",
            s.l_lower_bound,
            if l >= s.l_lower_bound {
                "satisfied"
            } else {
                "violated"
            }
        ),
    );
    line("hover linearisation stable up to eps", boundary);
    let verdict = if a.eps < s.printed.eps_star {
        "inside the paper's certificate"
    } else {
        "outside the paper's certificate (a sufficient condition: see the boundary above)"
    };
    line("configured eps", format!("{}: {verdict}", a.eps));
    format!("section 6 analysis\n{out}")
}
