//! The explorer end to end under Xvfb on lavapipe with the validation layer: a scripted drag
//! of an ETF's centre, Ctrl+S, and a screenshot once the view has refined; then the saved
//! session is checked against `voxmix edit` (same model) and `voxmix render --session` (same
//! 3D-view pixels within 2/255). Also a damaged session (opens with a message) and a resize,
//! a minimize/restore and Ctrl+S by real X events (xdotool, through XTEST).
//!
//! Each test starts its own Xvfb (`-displayfd`: the server picks a free display) and FAILS
//! when none can be started (install `xvfb` and `xdotool`, see `tools/setup-debian.sh`). The
//! tests hold one process-wide lock while a window is open, so their windows never run at the
//! same time (cargo runs a file's tests on parallel threads).

use std::io::BufRead as _;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

use voxmix::explore::edits::{Edit, EditList};
use voxmix::gmm::model::Model;
use voxmix::view::session::Session;

use crate::support::models::assert_same_mixture;

const HEAD: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/headsq.nrrd");

/// The summary line `voxmix --validation view` prints at a clean exit.
const CLEAN: &str = "0 validation message(s), 0 leaked allocation(s)";

fn voxmix() -> Command {
    Command::new(env!("CARGO_BIN_EXE_voxmix"))
}

/// One window test at a time (module docs); a failed test does not block the others.
fn serial() -> MutexGuard<'static, ()> {
    static WINDOWS: Mutex<()> = Mutex::new(());
    WINDOWS
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// Runs `cmd`, asserts that it succeeded (its stderr otherwise) and returns its stdout.
fn run_ok(cmd: &mut Command) -> String {
    let out = cmd.output().expect("run");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// A window test's start: the window lock, its own Xvfb and a temporary folder (dropped in
/// the reverse order: folder, server, lock).
fn window_test() -> (MutexGuard<'static, ()>, Xvfb, tempfile::TempDir) {
    let lock = serial();
    (lock, Xvfb::start(), tempfile::tempdir().expect("tempdir"))
}

/// An Xvfb server on a display it chose itself, killed on drop.
struct Xvfb {
    child: Child,
    display: String,
}

impl Xvfb {
    fn start() -> Self {
        let mut child = Command::new("Xvfb")
            .args([
                "-displayfd",
                "1",
                "-screen",
                "0",
                "1280x800x24",
                "-nolisten",
                "tcp",
            ])
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap_or_else(|e| {
                panic!("cannot start Xvfb ({e}): install it (apt-get install xvfb)")
            });
        // Xvfb writes the display number once it accepts connections.
        let stdout = child.stdout.take().expect("piped stdout");
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let mut line = String::new();
            let _ = std::io::BufReader::new(stdout).read_line(&mut line);
            let _ = tx.send(line);
        });
        let line = rx.recv_timeout(Duration::from_secs(30)).unwrap_or_default();
        match line.trim().parse::<u32>() {
            Ok(n) => Xvfb {
                child,
                display: format!(":{n}"),
            },
            Err(_) => {
                let _ = child.kill();
                let _ = child.wait();
                panic!("Xvfb started but reported no display within 30 s (got {line:?})");
            }
        }
    }

    /// `xdotool ARGS` on this display; panics when xdotool is missing or fails.
    fn xdo(&self, args: &[&str]) -> String {
        let out = Command::new("xdotool")
            .env("DISPLAY", &self.display)
            .args(args)
            .output()
            .unwrap_or_else(|e| panic!("cannot run xdotool ({e}): apt-get install xdotool"));
        assert!(
            out.status.success(),
            "xdotool {args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stdout).into_owned()
    }
}

impl Drop for Xvfb {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn fit_model(dir: &Path) -> PathBuf {
    let model = dir.join("m.json");
    run_ok(voxmix().args(["fit", HEAD, "-k", "4", "-o"]).arg(&model));
    model
}

/// Runs `voxmix --validation view HEAD …` on `display` and returns stdout.
fn view(display: &str, args: &[&std::ffi::OsStr]) -> String {
    let mut all: Vec<&std::ffi::OsStr> = vec![HEAD.as_ref()];
    all.extend_from_slice(args);
    view_args(display, &all)
}

/// Runs `voxmix --validation view --window 900x560 ARGS` on `display`, asserts a clean exit
/// (success, no validation message, no leak) and returns stdout.
fn view_args(display: &str, args: &[&std::ffi::OsStr]) -> String {
    let out = voxmix()
        .env("DISPLAY", display)
        .env_remove("WAYLAND_DISPLAY")
        .arg("--validation")
        .arg("view")
        .args(["--window", "900x560"])
        .args(args)
        .output()
        .expect("run view");
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "view failed: {}\n{stdout}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains(CLEAN), "{stdout}");
    stdout
}

/// The numbers after `key` in `text`, e.g. `view [x, y]`.
fn numbers_after(text: &str, key: &str) -> Vec<f64> {
    let i = text
        .find(key)
        .unwrap_or_else(|| panic!("{key} not in {text}"));
    let rest = &text[i + key.len()..];
    let end = rest.find(']').expect("closing bracket");
    rest[..end]
        .trim_start_matches([' ', '['])
        .split(',')
        .map(|s| s.trim().parse::<f64>().expect("number"))
        .collect()
}

#[test]
fn scripted_drag_saves_a_session_that_replays_and_renders_identically() {
    let (_one_window, x, d) = window_test();
    let model = fit_model(d.path());
    let session = d.path().join("s.json");
    let shot = d.path().join("shot.png");
    let script = d.path().join("drag.json");
    std::fs::write(
        &script,
        r#"{"format": "voxmix-script", "version": 1, "events": [
          {"kind": "move", "at_ms": 0, "target": "etf:c1:centre"},
          {"kind": "press", "at_ms": 100, "button": "left"},
          {"kind": "move", "at_ms": 200, "target": "etf:c1:centre", "offset": [10, -5]},
          {"kind": "move", "at_ms": 300, "target": "etf:c1:centre", "offset": [20, -10]},
          {"kind": "move", "at_ms": 400, "target": "etf:c1:centre", "offset": [30, -15]},
          {"kind": "release", "at_ms": 600, "button": "left"},
          {"kind": "key", "at_ms": 800, "key": "S", "ctrl": true},
          {"kind": "key", "at_ms": 900, "key": "Escape"}
        ]}"#,
    )
    .expect("write script");
    let stdout = view(
        &x.display,
        &[
            "--model".as_ref(),
            model.as_os_str(),
            "--session".as_ref(),
            session.as_os_str(),
            "--script".as_ref(),
            script.as_os_str(),
            "--screenshot".as_ref(),
            shot.as_os_str(),
        ],
    );
    // (a) The session holds one translate of c1, and `voxmix edit` with that edit list gives
    // the session's model.
    let s = Session::load(&session).expect("session saved by Ctrl+S");
    let [Edit::Translate { component, delta }] = s.edits.edits.as_slice() else {
        panic!("expected one translate, got {:?}", s.edits.edits)
    };
    assert_eq!(component, "c1");
    assert!(delta[0] > 0.0 && delta[1] > 0.0, "right and up: {delta:?}");
    let edits = d.path().join("e.json");
    EditList::new(s.edits.edits.clone())
        .save(&edits)
        .expect("write edits");
    let edited = d.path().join("edited.json");
    run_ok(
        voxmix()
            .arg("edit")
            .arg(&model)
            .arg(&edits)
            .arg("-o")
            .arg(&edited),
    );
    let by_cli = Model::load(&edited).expect("edited model");
    assert_eq!(by_cli.components, s.model.components);
    // (b) The histogram shows the moved ellipse: its centre dot at the new mean (Esc has
    // deselected it, so no handle covers the dot of a small ellipse).
    let img = image::open(&shot).expect("screenshot").to_rgb8();
    let hist_min = numbers_after(&stdout, "histogram at");
    let hist_size = numbers_after(&stdout, "histogram size");
    let i = voxmix::explore::find_component(&s.model, "c1").expect("c1");
    let c = &s.model.components[i];
    let px = hist_min[0] + c.mean[0] * hist_size[0];
    let py = hist_min[1] + (1.0 - c.mean[1]) * hist_size[1];
    let want = c.color.map(|v| (v.clamp(0.0, 1.0) * 255.0).round());
    let p = img.get_pixel(px.round() as u32, py.round() as u32).0;
    let dist: f64 = (0..3).map(|k| (f64::from(p[k]) - want[k]).abs()).sum();
    assert!(
        dist < 60.0,
        "centre dot at ({px}, {py}) is {p:?}, ETF colour {want:?}"
    );
    // (c) The 3D view equals the headless render of the session within 2/255.
    let r = render_session(&session, d.path());
    assert_eq!(
        [r.width(), r.height()],
        [s.camera.width, s.camera.height],
        "the session's camera is the view's size"
    );
    assert_view_is(&img, &r, &stdout, 1000);
}

/// The 3D view copied into the framebuffer under egui's frame (the default) shows exactly the
/// pixels that egui's textured quad shows (`--view-in-egui`, the path for devices without
/// transfers to the swapchain), and both are clean under validation.
#[test]
fn the_view_copied_under_egui_equals_the_view_egui_draws() {
    let (_one_window, x, d) = window_test();
    let model = fit_model(d.path());
    let shot = |name: &str, extra: &[&str]| {
        let path = d.path().join(name);
        let mut args: Vec<&std::ffi::OsStr> = vec![
            "--model".as_ref(),
            model.as_os_str(),
            "--screenshot".as_ref(),
            path.as_os_str(),
        ];
        args.extend(extra.iter().map(std::ffi::OsStr::new));
        let stdout = view(&x.display, &args);
        (image::open(&path).expect("screenshot").to_rgb8(), stdout)
    };
    let (copied, stdout) = shot("copied.png", &[]);
    let (drawn, stdout_drawn) = shot("drawn.png", &["--view-in-egui"]);
    assert!(
        stdout.contains("the 3D view is copied into the framebuffer"),
        "{stdout}"
    );
    assert!(
        stdout_drawn.contains("the 3D view is drawn by egui"),
        "{stdout_drawn}"
    );
    // The panels (cleared to their fill) and egui's own widgets look the same both ways:
    // the whole window but the status line's frame time.
    let status_top = copied.height() - 30;
    let ui_diff = (0..status_top)
        .flat_map(|y| (0..copied.width()).map(move |x| (x, y)))
        .filter(|&(x, y)| copied.get_pixel(x, y) != drawn.get_pixel(x, y))
        .count();
    assert_eq!(
        ui_diff, 0,
        "pixels of the window that differ between the two paths"
    );
    let at = numbers_after(&stdout, "view at");
    let size = numbers_after(&stdout, "] size");
    assert_eq!(at, numbers_after(&stdout_drawn, "view at"));
    let (x0, y0) = (at[0] as u32, at[1] as u32);
    let (mut worst, mut lit) = (0u8, 0usize);
    for y in y0..y0 + size[1] as u32 {
        for x in x0..x0 + size[0] as u32 {
            let (a, b) = (copied.get_pixel(x, y).0, drawn.get_pixel(x, y).0);
            worst = (0..3).fold(worst, |w, k| w.max(a[k].abs_diff(b[k])));
            lit += usize::from(a.iter().any(|&v| v > 8));
        }
    }
    assert_eq!(worst, 0, "largest difference between the two 3D views");
    assert!(lit > 1000, "the view shows the volume ({lit} lit pixels)");
}

/// `voxmix --validation render --session SESSION` into `dir`, as an image.
fn render_session(session: &Path, dir: &Path) -> image::RgbImage {
    let reference = dir.join("ref.png");
    run_ok(
        voxmix()
            .args(["--validation", "render", "--session"])
            .arg(session)
            .arg("-o")
            .arg(&reference),
    );
    image::open(&reference).expect("reference").to_rgb8()
}

/// The screenshot's 3D view (placed where the window's stdout says) equals `reference`
/// within 2/255, and the reference shows the volume (more than `min_lit` lit pixels).
fn assert_view_is(img: &image::RgbImage, r: &image::RgbImage, stdout: &str, min_lit: usize) {
    let view_min = numbers_after(stdout, "view at");
    let (x0, y0) = (view_min[0] as u32, view_min[1] as u32);
    let mut worst = 0u8;
    let mut lit = 0usize;
    for y in 0..r.height() {
        for x in 0..r.width() {
            let a = img.get_pixel(x0 + x, y0 + y).0;
            let b = r.get_pixel(x, y).0;
            for k in 0..3 {
                worst = worst.max(a[k].abs_diff(b[k]));
            }
            lit += usize::from(b.iter().any(|&v| v > 8));
        }
    }
    assert!(worst <= 2, "largest 3D-view difference {worst}/255");
    assert!(
        lit > min_lit,
        "the rendering shows the volume ({lit} lit pixels)"
    );
}

#[test]
fn a_damaged_session_opens_with_a_message_and_nothing_is_overwritten() {
    let (_one_window, x, d) = window_test();
    let model = fit_model(d.path());
    let session = d.path().join("s.json");
    std::fs::write(
        &session,
        "{\"format\": \"voxmix-session\", \"version\": 1, \"vol",
    )
    .expect("write");
    let shot = d.path().join("shot.png");
    let out = voxmix()
        .env("DISPLAY", &x.display)
        .env_remove("WAYLAND_DISPLAY")
        .args([
            "--validation",
            "view",
            HEAD,
            "--window",
            "640x400",
            "--model",
        ])
        .arg(&model)
        .arg("--session")
        .arg(&session)
        .arg("--screenshot")
        .arg(&shot)
        .output()
        .expect("run view");
    let stderr = String::from_utf8_lossy(&out.stderr);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stderr}");
    assert!(stdout.contains(CLEAN), "{stdout}");
    assert!(
        stderr.contains("s.json") && stderr.contains("damaged"),
        "{stderr}"
    );
    assert!(shot.exists());
    let text = std::fs::read_to_string(&session).expect("still there");
    assert!(
        text.ends_with("\"vol"),
        "the damaged file is left as it was"
    );
}

/// Waits for `path` to exist with a modification time after `since` (a session save).
fn wait_for_write(path: &Path, since: std::time::SystemTime, child: &mut Child) {
    let t = Instant::now();
    loop {
        let written = std::fs::metadata(path)
            .and_then(|m| m.modified())
            .is_ok_and(|m| m > since);
        if written {
            return;
        }
        if let Ok(Some(s)) = child.try_wait() {
            panic!("view exited ({s}) before writing {}", path.display());
        }
        assert!(
            t.elapsed() < Duration::from_secs(60),
            "Ctrl+S by a real X event did not write {}",
            path.display()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

#[test]
fn real_x_events_resize_minimize_restore_and_save() {
    let (_one_window, x, d) = window_test();
    let model = fit_model(d.path());
    let session = d.path().join("s.json");
    let mut child = voxmix()
        .env("DISPLAY", &x.display)
        .env_remove("WAYLAND_DISPLAY")
        .args([
            "--validation",
            "view",
            HEAD,
            "--window",
            "640x400",
            "--model",
        ])
        .arg(&model)
        .arg("--session")
        .arg(&session)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start view");
    // The window, by its title.
    let t = Instant::now();
    let id = loop {
        let o = Command::new("xdotool")
            .env("DISPLAY", &x.display)
            .args(["search", "--name", "voxmix"])
            .output()
            .expect("xdotool (apt-get install xdotool)");
        let s = String::from_utf8_lossy(&o.stdout).trim().to_string();
        if let Some(first) = s.lines().next() {
            break first.to_string();
        }
        if let Ok(Some(s)) = child.try_wait() {
            let out = child.wait_with_output().expect("output");
            panic!(
                "view exited ({s}) before its window appeared: {}",
                String::from_utf8_lossy(&out.stderr)
            );
        }
        assert!(t.elapsed() < Duration::from_secs(120), "no voxmix window");
        std::thread::sleep(Duration::from_millis(200));
    };
    // Input through XTEST, as from a real keyboard and mouse: the pointer over the window and
    // keyboard focus on it (no window manager runs, so focus is set directly).
    let ctrl_s = |x: &Xvfb| {
        x.xdo(&["mousemove", "--window", &id, "100", "100"]);
        x.xdo(&["windowfocus", "--sync", &id]);
        x.xdo(&["key", "ctrl+s"]);
    };
    std::thread::sleep(Duration::from_secs(2));
    let since = std::time::SystemTime::now();
    std::thread::sleep(Duration::from_millis(20));
    ctrl_s(&x);
    wait_for_write(&session, since, &mut child);
    let before = Session::load(&session).expect("first save");
    // Resize, then minimize (unmap: iconifying without a window manager) and restore.
    x.xdo(&["windowsize", &id, "900", "600"]);
    std::thread::sleep(Duration::from_secs(2));
    x.xdo(&["windowunmap", "--sync", &id]);
    std::thread::sleep(Duration::from_secs(1));
    x.xdo(&["windowmap", "--sync", &id]);
    std::thread::sleep(Duration::from_secs(2));
    let since = std::time::SystemTime::now();
    std::thread::sleep(Duration::from_millis(20));
    ctrl_s(&x);
    wait_for_write(&session, since, &mut child);
    let after = Session::load(&session).expect("second save");
    x.xdo(&["windowfocus", "--sync", &id]);
    x.xdo(&["key", "ctrl+q"]);
    let t = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().expect("wait") {
            break s;
        }
        if t.elapsed() > Duration::from_secs(60) {
            let _ = child.kill();
            panic!("view did not quit on Ctrl+Q");
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    let out = child.wait_with_output().expect("output");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains(CLEAN), "{stdout}");
    assert!(before.edits.edits.is_empty() && after.edits.edits.is_empty());
    let (b, a) = (&before.camera, &after.camera);
    assert!(
        b.width < 640 && b.height < 400,
        "the view is a part of the 640x400 window: {}x{}",
        b.width,
        b.height
    );
    assert!(
        a.width > b.width && a.height > b.height && a.width < 900 && a.height < 600,
        "the view followed the resize to 900x600: {}x{} -> {}x{}",
        b.width,
        b.height,
        a.width,
        a.height
    );
}

/// A two-variable space in the window (docs/features.md#two-variable-spaces): `view A --y
/// value:B` fits on the pair features, opens, refines and writes its screenshot with zero
/// validation messages.
#[test]
fn a_two_variable_space_opens_in_the_window() {
    let (_one_window, x, d) = window_test();
    let (_, _, pa, pb) = crate::pair_spaces::two_files(d.path());
    let shot = d.path().join("pair.png");
    let out = voxmix()
        .env("DISPLAY", &x.display)
        .env_remove("WAYLAND_DISPLAY")
        .args(["--validation", "view"])
        .arg(&pa)
        .arg("--y")
        .arg(format!("value:{}", pb.display()))
        .args(["-k", "3", "--window", "640x400", "--screenshot"])
        .arg(&shot)
        .output()
        .expect("run view");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains(CLEAN), "{stdout}");
    let img = image::open(&shot).expect("screenshot").to_rgb8();
    assert_eq!(img.dimensions(), (640, 400));
}

/// Highlighting on hover (L): with one red ETF and the others green, hovering a green one for
/// longer than the dwell dims the red one tenfold in the 3D view; without L the view keeps it.
#[test]
fn hovering_an_etf_with_highlight_on_dims_the_others() {
    let (_one_window, x, d) = window_test();
    let fitted = Model::load(&fit_model(d.path())).expect("model");
    let mut m = fitted.clone();
    for (j, c) in m.components.iter_mut().enumerate() {
        c.visible = true;
        c.color = if j == 0 {
            [1.0, 0.0, 0.0]
        } else {
            [0.0, 1.0, 0.0]
        };
    }
    let model = d.path().join("rg.json");
    m.save(&model).expect("save");
    let mut red = Vec::new();
    for highlight in [false, true] {
        let script = d.path().join(format!("hover_{highlight}.json"));
        let key = if highlight {
            r#"{"kind": "key", "at_ms": 0, "key": "L"},"#
        } else {
            ""
        };
        std::fs::write(
            &script,
            format!(
                r#"{{"format": "voxmix-script", "version": 1, "events": [{key}
                  {{"kind": "move", "at_ms": 100, "target": "etf:c1:centre"}},
                  {{"kind": "move", "at_ms": 1500, "target": "etf:c1:centre"}}
                ]}}"#
            ),
        )
        .expect("write script");
        let shot = d.path().join(format!("hover_{highlight}.png"));
        let stdout = view(
            &x.display,
            &[
                "--model".as_ref(),
                model.as_os_str(),
                "--script".as_ref(),
                script.as_os_str(),
                "--screenshot".as_ref(),
                shot.as_os_str(),
            ],
        );
        let img = image::open(&shot).expect("screenshot").to_rgb8();
        let at = numbers_after(&stdout, "view at");
        let size = numbers_after(&stdout, "size");
        let (mut sum, mut n) = (0.0, 0.0);
        for y in at[1] as u32..(at[1] + size[1]) as u32 {
            for x in at[0] as u32..(at[0] + size[0]) as u32 {
                sum += f64::from(img.get_pixel(x, y).0[0]);
                n += 1.0;
            }
        }
        red.push(sum / n);
    }
    eprintln!(
        "mean red of the view: plain {:.2}, highlighted {:.2}",
        red[0], red[1]
    );
    assert!(red[0] > 1.0, "the red ETF must show: {red:?}");
    assert!(
        red[1] < 0.5 * red[0],
        "highlight did not dim the red ETF: {red:?}"
    );
}

/// Visibility in the window (O): every frame rendered with it on traces one share per
/// component; the first frame shows every ETF, and after the red ETF is selected and hidden
/// (click, V) the last frame gives it none while the others still show; the shares are
/// fractions of the image's opacity (sum in (0, 1]). The refined frame's visibility per
/// histogram bin adds up to the same opacity (within 1e-4: fixed-point sums against f32
/// shares) and the overlay shows on the histogram: the screenshot has magenta pixels (the
/// overlay over the counts, which are grey while it shows) in the histogram, some of them
/// within 12 pixels of the ten most visible bins.
#[test]
fn visibility_bars_and_overlay_follow_what_the_view_shows() {
    let (_one_window, x, d) = window_test();
    let mut m = Model::load(&fit_model(d.path())).expect("model");
    for c in &mut m.components {
        c.visible = true;
    }
    let model = d.path().join("all.json");
    m.save(&model).expect("save");
    let script = d.path().join("vis.json");
    std::fs::write(
        &script,
        r#"{"format": "voxmix-script", "version": 1, "events": [
          {"kind": "key", "at_ms": 0, "key": "O"},
          {"kind": "move", "at_ms": 600, "target": "etf:c0:centre"},
          {"kind": "press", "at_ms": 700, "button": "left"},
          {"kind": "release", "at_ms": 800, "button": "left"},
          {"kind": "key", "at_ms": 900, "key": "V"}
        ]}"#,
    )
    .expect("write script");
    let trace = d.path().join("trace.jsonl");
    let shot = d.path().join("vis.png");
    let stdout = view(
        &x.display,
        &[
            "--model".as_ref(),
            model.as_os_str(),
            "--script".as_ref(),
            script.as_os_str(),
            "--trace".as_ref(),
            trace.as_os_str(),
            "--screenshot".as_ref(),
            shot.as_os_str(),
        ],
    );
    let text = std::fs::read_to_string(&trace).expect("trace");
    let refined: Vec<serde_json::Value> = text
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v["kind"] == "render" && v["refined"].is_object())
        .map(|v| v["refined"].clone())
        .collect();
    let last_refined = refined.last().expect("a refined frame");
    let bins = &last_refined["bin_visibility"];
    let shares_sum: f64 = last_refined["visibility"]
        .as_array()
        .expect("per-ETF shares of the refined frame")
        .iter()
        .filter_map(serde_json::Value::as_f64)
        .sum();
    let total = bins["total"].as_f64().expect("bin visibility total");
    eprintln!("bin visibility: {bins}");
    assert!(
        (total - shares_sum).abs() <= 1e-4,
        "bins {total} vs ETF shares {shares_sum}"
    );
    assert!(bins["lit"].as_u64().expect("lit") >= 10, "{bins}");
    let [bx, by] = [0, 1].map(|k| bins["bins"][k].as_f64().expect("bins"));
    let top: Vec<[f64; 3]> = bins["top"]
        .as_array()
        .expect("top bins")
        .iter()
        .map(|t| [0, 1, 2].map(|k| t[k].as_f64().expect("top entry")))
        .collect();
    let img = image::open(&shot).expect("screenshot").to_rgb8();
    let hist_min = numbers_after(&stdout, "histogram at");
    let hist_size = numbers_after(&stdout, "histogram size");
    // Overlay pixels: magenta over the grey counts (grey has r = g = b; no ETF of this
    // four-component model is magenta), inside the histogram, near the most visible bins.
    let (x0, y0) = (hist_min[0].ceil() as u32, hist_min[1].ceil() as u32);
    let (x1, y1) = (
        (hist_min[0] + hist_size[0]).floor() as u32,
        (hist_min[1] + hist_size[1]).floor() as u32,
    );
    let mut magenta = Vec::new();
    for y in y0..y1 {
        for x in x0..x1 {
            let [r, g, b] = img.get_pixel(x, y).0.map(i32::from);
            if r > 150 && b > 150 && g < r.min(b) - 70 {
                magenta.push([f64::from(x), f64::from(y)]);
            }
        }
    }
    let near_top = |p: &[f64; 2]| {
        top.iter().any(|t| {
            let cx = hist_min[0] + (t[0] + 0.5) / bx * hist_size[0];
            let cy = hist_min[1] + (1.0 - (t[1] + 0.5) / by) * hist_size[1];
            (p[0] - cx).abs() <= 12.0 && (p[1] - cy).abs() <= 12.0
        })
    };
    let close = magenta.iter().filter(|p| near_top(p)).count();
    eprintln!(
        "overlay: {} magenta pixels, {close} near the top bins",
        magenta.len()
    );
    assert!(
        magenta.len() >= 20 && close >= 5,
        "overlay: {} magenta pixels in the histogram, {close} near the most visible bins {top:?}",
        magenta.len()
    );
    let shares: Vec<Vec<f64>> = text
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v["kind"] == "render")
        .filter_map(|v| {
            v["visibility"]
                .as_array()
                .map(|a| a.iter().filter_map(serde_json::Value::as_f64).collect())
        })
        .collect();
    let k = m.components.len();
    assert!(shares.len() >= 2, "frames with visibility: {shares:?}");
    let (first, last) = (&shares[0], &shares[shares.len() - 1]);
    eprintln!("visibility: first {first:?}, last {last:?}");
    for v in [first, last] {
        assert_eq!(v.len(), k, "one share per component");
        let sum: f64 = v.iter().sum();
        assert!(sum > 0.0 && sum <= 1.0 + 1e-9, "shares sum {sum}");
        assert!(v.iter().all(|x| *x >= 0.0), "{v:?}");
    }
    assert!(first[0] > 0.0, "c0 shows before it is hidden: {first:?}");
    assert_eq!(last[0], 0.0, "hidden c0 has no share: {last:?}");
    assert!(last[1..].iter().sum::<f64>() > 0.0, "{last:?}");
}

/// The "fit" lines of a `--trace` file.
fn fit_traces(trace: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(trace)
        .expect("trace")
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v["kind"] == "fit")
        .collect()
}

/// Fitting from the window: A adds one component to the shown model, and the saved session's
/// model is the one `voxmix fit --add 1 --model M` writes (the same mixture within 1e-9; the
/// old components keep their names, colours and opacities); F fits K anew (the trace's
/// log-likelihood equals that of `voxmix fit -k 4`), and Ctrl+Z after it restores the
/// history the fit replaced exactly: the model as fitted and the edit made before (a removal).
#[test]
fn fit_and_add_from_the_window_with_undo_across_the_refit() {
    let (_one_window, x, d) = window_test();
    let model = fit_model(d.path());
    let m4 = Model::load(&model).expect("model");
    let added = d.path().join("added.json");
    run_ok(
        voxmix()
            .args(["fit", HEAD, "--add", "1", "--model"])
            .arg(&model)
            .arg("-o")
            .arg(&added),
    );
    let m5 = Model::load(&added).expect("added model");
    assert_eq!(m5.components.len(), 5);
    // Runs the window on the 4-component model with `events`, saving to NAME.json.
    let run = |name: &str, events: &str| {
        let session = d.path().join(format!("{name}.json"));
        let script = d.path().join(format!("{name}_script.json"));
        let trace = d.path().join(format!("{name}_trace.jsonl"));
        let shot = d.path().join(format!("{name}.png"));
        std::fs::write(
            &script,
            format!(r#"{{"format": "voxmix-script", "version": 1, "events": [{events}]}}"#),
        )
        .expect("write script");
        view(
            &x.display,
            &[
                "--model".as_ref(),
                model.as_os_str(),
                "--session".as_ref(),
                session.as_os_str(),
                "--script".as_ref(),
                script.as_os_str(),
                "--trace".as_ref(),
                trace.as_os_str(),
                "--screenshot".as_ref(),
                shot.as_os_str(),
            ],
        );
        let s = Session::load(&session).expect("session saved by Ctrl+S");
        (s, fit_traces(&trace))
    };
    // A, then save.
    let (s, fits) = run(
        "add",
        r#"{"kind": "key", "at_ms": 0, "key": "A"},
           {"kind": "key", "at_ms": 1500, "key": "S", "ctrl": true}"#,
    );
    assert!(s.edits.edits.is_empty(), "{:?}", s.edits.edits);
    assert_same_mixture(&s.fitted, &m5, 1e-9, "window add vs fit --add");
    for (c, c0) in s.fitted.components.iter().zip(&m4.components) {
        assert_eq!(
            (c.color, c.opacity, c.visible),
            (c0.color, c0.opacity, c0.visible)
        );
    }
    assert_eq!(s.fitted.components[4].name, "c4");
    assert_eq!(fits.len(), 1, "{fits:?}");
    assert_eq!(fits[0]["k"], 5);
    // Select c0, remove it, fit K = 4 anew (F), undo the fit, save.
    let (s, fits) = run(
        "refit",
        r#"{"kind": "move", "at_ms": 0, "target": "etf:c0:centre"},
           {"kind": "press", "at_ms": 100, "button": "left"},
           {"kind": "release", "at_ms": 200, "button": "left"},
           {"kind": "key", "at_ms": 400, "key": "Delete"},
           {"kind": "key", "at_ms": 700, "key": "F"},
           {"kind": "key", "at_ms": 2200, "key": "Z", "ctrl": true},
           {"kind": "key", "at_ms": 2600, "key": "S", "ctrl": true}"#,
    );
    assert_eq!(fits.len(), 1, "{fits:?}");
    assert_eq!(fits[0]["k"], 4);
    let ll = fits[0]["log_likelihood_per_voxel"]
        .as_f64()
        .expect("log-likelihood");
    let ll4 = m4.fit.as_ref().expect("fit info").log_likelihood_per_voxel;
    assert!(
        (ll - ll4).abs() <= 1e-9 * ll4.abs(),
        "refit {ll} vs fit -k 4 {ll4}"
    );
    assert_same_mixture(&s.fitted, &m4, 1e-9, "undo restores the model as fitted");
    let [Edit::Remove { component }] = s.edits.edits.as_slice() else {
        panic!(
            "expected the removal before the fit, got {:?}",
            s.edits.edits
        )
    };
    assert_eq!(component, "c0");
    assert_eq!(s.model.components.len(), 3);
}

/// Ctrl+O: a window started without a session opens one by its path (typed into the dialog;
/// a path that does not exist first gives a message and changes nothing), continues its edit
/// list, and Ctrl+S then saves to the opened file: the saved edits are the opened session's
/// nudge followed by the one made after opening.
#[test]
fn ctrl_o_opens_a_session_and_ctrl_s_saves_to_it() {
    let (_one_window, x, d) = window_test();
    let model = fit_model(d.path());
    let session = d.path().join("s.json");
    let run = |name: &str, with_session: bool, events: &str| {
        let script = d.path().join(format!("{name}.json"));
        let shot = d.path().join(format!("{name}.png"));
        std::fs::write(
            &script,
            format!(r#"{{"format": "voxmix-script", "version": 1, "events": [{events}]}}"#),
        )
        .expect("write script");
        let mut args: Vec<&std::ffi::OsStr> = vec![
            "--model".as_ref(),
            model.as_os_str(),
            "--script".as_ref(),
            script.as_os_str(),
            "--screenshot".as_ref(),
            shot.as_os_str(),
        ];
        if with_session {
            args.extend(["--session".as_ref(), session.as_os_str()]);
        }
        view(&x.display, &args);
    };
    // A session with one nudge of c0 (Tab selects c0, ArrowUp nudges it).
    run(
        "first",
        true,
        r#"{"kind": "key", "at_ms": 0, "key": "Tab"},
           {"kind": "key", "at_ms": 200, "key": "ArrowUp"},
           {"kind": "key", "at_ms": 500, "key": "S", "ctrl": true}"#,
    );
    let first = Session::load(&session).expect("first session");
    assert_eq!(first.edits.edits.len(), 1, "{:?}", first.edits.edits);
    let missing = d.path().join("missing.json");
    let events = format!(
        r#"{{"kind": "key", "at_ms": 0, "key": "O", "ctrl": true}},
           {{"kind": "text", "at_ms": 300, "text": {missing:?}}},
           {{"kind": "key", "at_ms": 500, "key": "Enter"}},
           {{"kind": "key", "at_ms": 800, "key": "O", "ctrl": true}},
           {{"kind": "text", "at_ms": 1100, "text": {good:?}}},
           {{"kind": "key", "at_ms": 1300, "key": "Enter"}},
           {{"kind": "key", "at_ms": 1700, "key": "Tab"}},
           {{"kind": "key", "at_ms": 1900, "key": "ArrowRight"}},
           {{"kind": "key", "at_ms": 2200, "key": "S", "ctrl": true}}"#,
        missing = missing.display().to_string(),
        good = session.display().to_string(),
    );
    run("second", false, &events);
    let s = Session::load(&session).expect("saved to the opened session");
    assert_eq!(s.edits.edits.len(), 2, "{:?}", s.edits.edits);
    assert_eq!(s.edits.edits[0], first.edits.edits[0]);
    let Edit::Translate { component, delta } = &s.edits.edits[1] else {
        panic!("expected a nudge, got {:?}", s.edits.edits[1])
    };
    assert_eq!(component, "c0");
    assert!(delta[0] > 0.0 && delta[1] == 0.0, "{delta:?}");
    assert!(!missing.exists());
}

/// A time series in the window: step to t = 1 (`.`), nudge c1 there, save; reopen that
/// session, step to t = 2 and save again. The step-1 session holds step 1's suggestive model
/// with the edit; the step-2 session's model is that edit propagated coherently from step 1,
/// exactly as `voxmix series render --edits … --at 1 --write-models` propagates it; and the
/// window's 3D view equals `voxmix render --session` of the step-2 session within 2/255.
#[test]
fn a_series_steps_and_carries_an_edit_to_the_next_step() {
    let (_one_window, x, d) = window_test();
    let p = d.path();
    run_ok(
        Command::new(env!("CARGO_BIN_EXE_voxmix-make-shells"))
            .args(["--size", "24", "--steps", "3", "--seed", "3", "-o"])
            .arg(p.join("shells")),
    );
    let pattern = p.join("shells/shells_t*.nrrd");
    run_ok(
        voxmix()
            .args(["--device", "cpu", "series", "fit"])
            .arg(&pattern)
            .args(["-k", "4", "--bins", "64", "-o"])
            .arg(p.join("models")),
    );
    let window = |session: &Path, script: &str, shot: &Path| -> String {
        let sp = p.join("script.json");
        std::fs::write(&sp, script).expect("write script");
        let models = p.join("models");
        view_args(
            &x.display,
            &[
                "--series".as_ref(),
                pattern.as_os_str(),
                "--models".as_ref(),
                models.as_os_str(),
                "--session".as_ref(),
                session.as_os_str(),
                "--script".as_ref(),
                sp.as_os_str(),
                "--screenshot".as_ref(),
                shot.as_os_str(),
            ],
        )
    };
    // Run 1: step 0 → 1, select c1 (Tab Tab), nudge it right, save at step 1.
    let s1 = p.join("s1.json");
    window(
        &s1,
        r#"{"format": "voxmix-script", "version": 1, "events": [
          {"kind": "key", "at_ms": 300, "key": "Period"},
          {"kind": "key", "at_ms": 1200, "key": "Tab"},
          {"kind": "key", "at_ms": 1400, "key": "Tab"},
          {"kind": "key", "at_ms": 1600, "key": "ArrowRight"},
          {"kind": "key", "at_ms": 2000, "key": "S", "ctrl": true},
          {"kind": "key", "at_ms": 2200, "key": "Escape"}
        ]}"#,
        &p.join("shot1.png"),
    );
    let a = Session::load(&s1).expect("step-1 session saved by Ctrl+S");
    assert_eq!(a.step, Some(1));
    let ss = a.series.as_ref().expect("a series session");
    assert_eq!(ss.steps, vec![0, 1, 2]);
    let step1 = Model::load(&p.join("models/step_001.json")).expect("step 1 model");
    assert_same_mixture(
        &a.fitted,
        &step1,
        1e-15,
        "the step-1 session's fitted model",
    );
    let [Edit::Translate { component, delta }] = a.edits.edits.as_slice() else {
        panic!("expected one translate, got {:?}", a.edits.edits)
    };
    assert_eq!(component, "c1");
    assert!(
        delta[0] > 0.0 && delta[1] == 0.0,
        "one bin right: {delta:?}"
    );
    // Run 2: reopen at step 1 with its edit, step to 2, save there.
    let s2 = p.join("s2.json");
    std::fs::copy(&s1, &s2).expect("copy session");
    let shot = p.join("shot2.png");
    let stdout = window(
        &s2,
        r#"{"format": "voxmix-script", "version": 1, "events": [
          {"kind": "key", "at_ms": 300, "key": "Period"},
          {"kind": "key", "at_ms": 1500, "key": "S", "ctrl": true},
          {"kind": "key", "at_ms": 1700, "key": "Escape"}
        ]}"#,
        &shot,
    );
    let b = Session::load(&s2).expect("step-2 session");
    assert_eq!(b.step, Some(2));
    // The same edit propagated by the command line.
    let edits = p.join("e.json");
    EditList::new(a.edits.edits.clone())
        .save(&edits)
        .expect("write edits");
    run_ok(
        voxmix()
            .args(["series", "render"])
            .arg(&pattern)
            .arg("--models")
            .arg(p.join("models"))
            .arg("--edits")
            .arg(&edits)
            .args([
                "--at",
                "1",
                "--width",
                "16",
                "--height",
                "12",
                "--write-models",
                "-o",
            ])
            .arg(p.join("cli")),
    );
    let cli2 = Model::load(&p.join("cli/models/step_002.json")).expect("propagated model");
    assert_same_mixture(&b.model, &cli2, 1e-12, "step 2 propagated in the window");
    let step2 = Model::load(&p.join("models/step_002.json")).expect("step 2 model");
    let i = voxmix::explore::find_component(&b.model, "c1").expect("c1");
    assert_ne!(
        b.model.components[i].mean, step2.components[i].mean,
        "the edit reached step 2"
    );
    // The window's 3D view is the headless render of the step-2 session.
    let r = render_session(&s2, p);
    let img = image::open(&shot).expect("screenshot").to_rgb8();
    assert_view_is(&img, &r, &stdout, 500);
}

/// Refinement in bands is cancelled by the next edit: with a small step the full-resolution
/// frame takes many band budgets, two nudges 300 ms apart land while it refines, the trace
/// shows bands of a refinement followed by a preview before that refinement completed, and
/// the final refined view still equals `voxmix render --session` of the saved session.
#[test]
fn an_edit_during_refinement_cancels_it_and_the_view_still_refines_exactly() {
    let (_one_window, x, d) = window_test();
    let model = fit_model(d.path());
    let session = d.path().join("s.json");
    let script = |name: &str, events: &str| {
        let p = d.path().join(format!("{name}.json"));
        std::fs::write(
            &p,
            format!(r#"{{"format": "voxmix-script", "version": 1, "events": [{events}]}}"#),
        )
        .expect("write script");
        p
    };
    // A session to start from, then its step made small (a slow full-resolution frame).
    let save = script(
        "save",
        r#"{"kind": "key", "at_ms": 0, "key": "S", "ctrl": true}"#,
    );
    let shot0 = d.path().join("first.png");
    view(
        &x.display,
        &[
            "--model".as_ref(),
            model.as_os_str(),
            "--session".as_ref(),
            session.as_os_str(),
            "--script".as_ref(),
            save.as_os_str(),
            "--screenshot".as_ref(),
            shot0.as_os_str(),
        ],
    );
    let mut json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&session).expect("session")).expect("json");
    json["render"]["step"] = serde_json::json!(0.05);
    std::fs::write(&session, json.to_string()).expect("write session");
    let nudges = script(
        "nudges",
        r#"{"kind": "key", "at_ms": 0, "key": "Tab"},
           {"kind": "key", "at_ms": 100, "key": "ArrowUp"},
           {"kind": "key", "at_ms": 400, "key": "ArrowUp"},
           {"kind": "key", "at_ms": 500, "key": "S", "ctrl": true}"#,
    );
    let shot = d.path().join("shot.png");
    let trace = d.path().join("trace.jsonl");
    let stdout = view(
        &x.display,
        &[
            "--session".as_ref(),
            session.as_os_str(),
            "--script".as_ref(),
            nudges.as_os_str(),
            "--trace".as_ref(),
            trace.as_os_str(),
            "--screenshot".as_ref(),
            shot.as_os_str(),
        ],
    );
    let renders: Vec<serde_json::Value> = std::fs::read_to_string(&trace)
        .expect("trace")
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).expect("trace line"))
        .filter(|r| r["kind"] == "render")
        .collect();
    // Refinements: bands until one completes; a preview in between cancels the one under way.
    let (mut cancelled, mut completed, mut in_bands) = (0, 0, false);
    for r in &renders {
        if r.get("band_blocks").is_some() {
            in_bands = true;
            if r.get("refined").is_some() {
                completed += 1;
                in_bands = false;
            }
        } else if in_bands {
            cancelled += 1;
            in_bands = false;
        }
    }
    assert!(cancelled >= 1, "no refinement was cancelled: {renders:?}");
    assert!(
        completed >= 2,
        "the first view and the last edit both refine: {renders:?}"
    );
    let s = Session::load(&session).expect("session");
    assert_eq!(s.edits.edits.len(), 2, "two nudges: {:?}", s.edits.edits);
    let r = render_session(&session, d.path());
    let img = image::open(&shot).expect("screenshot").to_rgb8();
    assert_view_is(&img, &r, &stdout, 1000);
}
