//! `mux-ocp init`: commented template scenarios that solve as they are.

/// A template for `plants` plants of `model`.
pub fn template(model: &str, plants: usize) -> Result<String, String> {
    if plants == 0 || plants > 64 {
        return Err(format!("--plants must be between 1 and 64, got {plants}"));
    }
    let head = |name: &str, step: f64, steps: usize| {
        format!(
            "# mux-ocp scenario template ({plants} x {model}); edit and run `mux-ocp solve {name}.toml`.\n\
             # Every key is explained in the README's scenario reference.\n\
             name = \"{name}\"\n\n\
             [horizon]\n\
             step = {step}          # h, seconds\n\
             steps = {steps}         # N (or: duration = T seconds)\n\n\
             [multiplex]\n\
             max_active = 1      # at most m plants driven per step\n\n\
             [solver]\n\
             method = \"pipeline\" # relax -> round -> schedule -> improve; or relax, schedule, zstate, mpcc\n\
             # max_iter = 3000\n\
             # tol = 1e-8\n\
             # time_limit = 600.0\n\
             # relax_hessian = \"auto\" # or \"exact\" (README: How it works)\n\
             # linear_solver = \"auto\" # ldl up to 8 plants, mumps beyond; or \"ldl\", \"mumps\"\n\
             # improve = true     # false: the paper's relax -> round -> schedule, no improvement phase\n\
             # [solver.ipopt]     # any Ipopt option, e.g. with linear_solver = \"mumps\":\n\
             # mumps_scaling = 1  # faster where the relaxation corrects the inertia often (README: Degenerate relaxations)\n"
        )
    };
    let mut s;
    match model {
        "satellite" => {
            s = head("satellites", 0.1, 300);
            for i in 0..plants {
                let tgt = 10.0 + 20.0 * i as f64;
                s += &format!(
                    "\n[[plant]]\nname = \"sat{}\"\nmodel = \"satellite\"\n# inertia = 1.0     # J in F(h pi / J); the paper's F uses J = 1\n\
                     initial = {{ angle_deg = 0.0, pi = 0.0 }}\nfinal = {{ angle_deg = {tgt:.1}, pi = 0.0 }}   # leave a key out to free it\n\
                     bounds = {{ tau = 0.05, pi = 0.1 }}   # |tau| <= 0.05 N m, |pi| <= 0.1 N m s (h*pi_max/J < 1)\n\
                     cost = {{ control = 1.0 }}            # sum r tau^2 / 2\n",
                    i + 1
                );
            }
        }
        "uw_vehicle" => {
            s = head("vehicles", 0.05, 400);
            for i in 0..plants {
                let a = 0.05 + 0.02 * i as f64;
                s += &format!(
                    "\n[[plant]]\nname = \"uw{}\"\nmodel = \"uw_vehicle\"\nmass = 1.0          # mass matrix m I\n\
                     initial = {{ angle_deg = 0.0, x1 = 0.0, x2 = 0.0, pi = 0.0, v1 = 0.0, v2 = 0.0 }}\n\
                     final = {{ angle_deg = 20.0, x1 = {a:.2}, x2 = {:.2}, pi = 0.0, v1 = 0.0, v2 = 0.0 }}\n\
                     bounds = {{ tau = 0.025, f1 = 0.05, f2 = 0.05, pi = 0.085, v1 = 0.05, v2 = 0.1 }}\n\
                     cost = {{ control = [1.0, 1.0, 1.0] }}  # weights of tau, f1, f2\n",
                    i + 1,
                    0.06 - 0.01 * i as f64
                );
            }
        }
        "rigid_body" => {
            s = head("rigid_bodies", 0.1, 200);
            let axes = [
                "[1.0, 0.0, 0.0]",
                "[0.0, 1.0, 0.0]",
                "[0.0, 0.0, 1.0]",
                "[1.0, 1.0, 0.0]",
            ];
            for i in 0..plants {
                s += &format!(
                    "\n[[plant]]\nname = \"rb{}\"\nmodel = \"rigid_body\"\ninertia = [2.0, 3.0, 4.0]   # diagonal, or a full 3x3 [[..],[..],[..]]\n\
                     initial = {{ angle_deg = 0.0, pi1 = 0.0, pi2 = 0.0, pi3 = 0.0 }}\n\
                     final = {{ angle_deg = 30.0, axis = {}, pi1 = 0.0, pi2 = 0.0, pi3 = 0.0 }}\n\
                     bounds = {{ u1 = 0.2, u2 = 0.2, u3 = 0.2, pi1 = 1.0, pi2 = 1.0, pi3 = 1.0 }}\n\
                     # norm_bound = [{{ components = [\"pi1\", \"pi2\", \"pi3\"], max = 0.8 }}]\n",
                    i + 1,
                    axes[i % axes.len()]
                );
            }
        }
        "linear" => {
            s = head("linear_plants", 0.1, 100);
            for i in 0..plants {
                s += &format!(
                    "\n[[plant]]\nname = \"lin{}\"\nmodel = \"linear\"\na = [[1.0, 0.1], [0.0, 1.0]]   # x_{{t+1}} = A x_t + B u_t\nb = [[0.005], [0.1]]\n\
                     initial = {{ x1 = {:.2}, x2 = 0.0 }}\nbounds = {{ u1 = 2.0 }}\n\
                     cost = {{ control = 1.0, state = {{ x2 = 0.1 }} }}\n\
                     terminal = {{ target = {{ x1 = 0.0, x2 = 0.0 }}, weight = {{ x1 = 100.0, x2 = 100.0 }} }}  # free final state, penalized\n",
                    i + 1,
                    1.0 - 0.5 * i as f64
                );
            }
        }
        other => {
            return Err(format!(
                "unknown model {other:?}; valid: satellite, uw_vehicle, rigid_body, linear"
            ));
        }
    }
    Ok(s)
}
