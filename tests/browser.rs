//! A real browser on the trainer pages: headless Chromium driven over WebDriver labels with arrow keys, presses good / bad on the frame on screen, keeps labels and presses through a dropped network, plays uploaded WebM clips frame by frame, and joins a study by a Prolific link through to its completion code.

mod common;

use common::TestApp;
use serde_json::{json, Value};
use std::os::unix::process::CommandExt;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// Chromium and ChromeDriver from Debian's packages (installed by `.ci/run`).
const CHROMIUM: &str = "/usr/bin/chromium";
const CHROMEDRIVER: &str = "/usr/bin/chromedriver";

struct Driver {
    child: Child,
    base: String,
    session: String,
    http: reqwest::Client,
    _profile: tempfile::TempDir,
}

impl Drop for Driver {
    fn drop(&mut self) {
        // Killing ChromeDriver alone would leave its Chromium running (and eating CPU).
        let group = format!("-{}", self.child.id());
        let _ = Command::new("kill").args(["-KILL", "--", &group]).status();
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The experiment page's Labels figure as shown (null before the page has it).
const LABELS_SHOWN: &str = "const f = [...document.querySelectorAll('#live .figures div')]\
                            .find(d => d.querySelector('dt').innerText === 'Labels');\
                            return f ? f.querySelector('dd').innerText : null;";

impl Driver {
    /// Signs in to the dashboard with the admin token and opens experiment 1's page.
    async fn open_experiment_page(&self, app: &TestApp) {
        self.goto(&format!("{}/admin", app.url)).await;
        self.eval(&format!(
            "document.querySelector('input[name=token]').value = {:?};\
             document.querySelector('input[name=token]').form.submit();",
            common::ADMIN_TOKEN
        ))
        .await;
        self.wait_for("return location.pathname;", |p| p == "/admin")
            .await;
        self.goto(&format!("{}/admin/experiments/1", app.url)).await;
    }

    /// Starts ChromeDriver and a headless Chromium session, or `None` where they are not installed.
    async fn start() -> Option<Driver> {
        Driver::start_on(None).await
    }

    /// A session emulating a phone: a 390 × 844 touch screen at 3× (an iPhone 12–14's size).
    async fn start_phone() -> Option<Driver> {
        Driver::start_on(Some(json!({
            "deviceMetrics": {"width": 390, "height": 844, "pixelRatio": 3.0, "touch": true},
            "userAgent": "Mozilla/5.0 (Linux; Android 14; Pixel 8) AppleWebKit/537.36 \
                          (KHTML, like Gecko) Chrome/120.0 Mobile Safari/537.36",
        })))
        .await
    }

    /// The smallest phone still sold: a 320 × 568 touch screen (iPhone SE, first model).
    async fn start_small_phone() -> Option<Driver> {
        Driver::start_on(Some(json!({
            "deviceMetrics": {"width": 320, "height": 568, "pixelRatio": 2.0, "touch": true},
            "userAgent": "Mozilla/5.0 (iPhone; CPU iPhone OS 15_8 like Mac OS X) \
                          AppleWebKit/605.1.15 (KHTML, like Gecko) Version/15.6 Mobile/15E148",
        })))
        .await
    }

    /// The same phone turned sideways: an 844 × 390 touch screen.
    async fn start_phone_landscape() -> Option<Driver> {
        Driver::start_on(Some(json!({
            "deviceMetrics": {"width": 844, "height": 390, "pixelRatio": 3.0, "touch": true},
            "userAgent": "Mozilla/5.0 (Linux; Android 14; Pixel 8) AppleWebKit/537.36 \
                          (KHTML, like Gecko) Chrome/120.0 Mobile Safari/537.36",
        })))
        .await
    }

    /// Starts ChromeDriver and a headless Chromium session (with `mobile_emulation`, if
    /// given), or `None` where they are not installed.
    async fn start_on(mobile_emulation: Option<Value>) -> Option<Driver> {
        if !std::path::Path::new(CHROMEDRIVER).exists() || !std::path::Path::new(CHROMIUM).exists()
        {
            assert!(
                std::env::var_os("CI").is_none(),
                "CI must install chromium and chromium-driver (.ci/run does)"
            );
            eprintln!("skipping: {CHROMEDRIVER} or {CHROMIUM} is not installed");
            return None;
        }
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .expect("a free port")
            .port();
        // Its own process group, so that Chromium, which ChromeDriver starts, ends with it.
        let child = Command::new(CHROMEDRIVER)
            .arg(format!("--port={port}"))
            .process_group(0)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("chromedriver starts");
        let http = reqwest::Client::new();
        let base = format!("http://127.0.0.1:{port}");
        let deadline = Instant::now() + Duration::from_secs(20);
        loop {
            let ready = http.get(format!("{base}/status")).send().await;
            if let Ok(r) = ready {
                let status: Value = r.json().await.unwrap_or_default();
                if status["value"]["ready"] == true {
                    break;
                }
            }
            assert!(
                Instant::now() < deadline,
                "chromedriver did not become ready"
            );
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        let profile = tempfile::tempdir().expect("profile dir");
        let mut chrome_options = json!({
            "binary": CHROMIUM,
            "args": [
                "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--disable-quic", "--no-first-run", "--disable-background-networking",
                "--disable-component-update", "--disable-sync", "--window-size=1000,800",
                format!("--user-data-dir={}", profile.path().display()),
            ]
        });
        if let Some(mobile) = mobile_emulation {
            chrome_options["mobileEmulation"] = mobile;
        }
        let capabilities = json!({"capabilities": {"alwaysMatch": {
            "browserName": "chrome",
            "goog:chromeOptions": chrome_options,
        }}});
        let created: Value = http
            .post(format!("{base}/session"))
            .json(&capabilities)
            .send()
            .await
            .expect("new session")
            .json()
            .await
            .expect("session json");
        let session = created["value"]["sessionId"]
            .as_str()
            .unwrap_or_else(|| panic!("no session: {created}"))
            .to_string();
        Some(Driver {
            child,
            base,
            session,
            http,
            _profile: profile,
        })
    }

    async fn command(&self, path: &str, body: Value) -> Value {
        let url = format!("{}/session/{}{path}", self.base, self.session);
        let response: Value = self
            .http
            .post(url)
            .json(&body)
            .send()
            .await
            .expect("webdriver command")
            .json()
            .await
            .expect("webdriver json");
        response["value"].clone()
    }

    async fn goto(&self, url: &str) {
        self.command("/url", json!({"url": url})).await;
    }

    async fn eval(&self, script: &str) -> Value {
        self.command("/execute/sync", json!({"script": script, "args": []}))
            .await
    }

    async fn press(&self, key: &str) {
        self.command(
            "/actions",
            json!({"actions": [{"type": "key", "id": "keyboard", "actions": [
                {"type": "keyDown", "value": key}, {"type": "keyUp", "value": key}
            ]}]}),
        )
        .await;
    }

    /// The centre of the first element `selector` matches, in viewport pixels.
    async fn centre(&self, selector: &str) -> (i64, i64) {
        let script = format!(
            "const r = document.querySelector({selector:?}).getBoundingClientRect();\
             return [Math.round(r.left + r.width / 2), Math.round(r.top + r.height / 2)];"
        );
        let at = self.eval(&script).await;
        (at[0].as_i64().unwrap_or(0), at[1].as_i64().unwrap_or(0))
    }

    /// Runs WebDriver pointer `actions` of a `kind` ("touch" or "mouse") pointer that starts
    /// at the centre of `selector`.
    async fn pointer(&self, kind: &str, selector: &str, actions: Vec<Value>) {
        let (x, y) = self.centre(selector).await;
        let mut all = vec![
            json!({"type": "pointerMove", "duration": 0, "origin": "viewport", "x": x, "y": y}),
        ];
        all.extend(actions);
        self.command(
            "/actions",
            json!({"actions": [{"type": "pointer", "id": kind,
                "parameters": {"pointerType": kind}, "actions": all}]}),
        )
        .await;
    }

    /// Taps the centre of the first element `selector` matches with a finger (a WebDriver
    /// touch pointer: pointerdown, then pointerup, as on a phone's screen).
    async fn tap(&self, selector: &str) {
        let (down, up) = (
            json!({"type": "pointerDown", "button": 0}),
            json!({"type": "pointerUp", "button": 0}),
        );
        self.pointer("touch", selector, vec![down, up]).await;
    }

    /// A finger that lands on `selector` and slides `dy` pixels down before it lifts: the
    /// start of a scroll.
    async fn swipe(&self, selector: &str, dy: i64) {
        let slide =
            json!({"type": "pointerMove", "duration": 200, "origin": "pointer", "x": 0, "y": dy});
        let (down, up) = (
            json!({"type": "pointerDown", "button": 0}),
            json!({"type": "pointerUp", "button": 0}),
        );
        self.pointer("touch", selector, vec![down, slide, up]).await;
    }

    /// Clicks the centre of the first element `selector` matches with the mouse.
    async fn click(&self, selector: &str) {
        let (down, up) = (
            json!({"type": "pointerDown", "button": 0}),
            json!({"type": "pointerUp", "button": 0}),
        );
        self.pointer("mouse", selector, vec![down, up]).await;
    }

    /// Cuts the page off the network (every request fails at once, `navigator.onLine` is
    /// false) or puts it back, as a trainer's train going through a tunnel would.
    async fn set_offline(&self, offline: bool) {
        self.network(offline, 0).await;
        let online = self.eval("return navigator.onLine;").await;
        assert_eq!(online, !offline, "navigator.onLine follows the emulation");
    }

    /// Every request of the page takes `latency_ms` longer, as on a phone's slow network.
    async fn throttle(&self, latency_ms: u64) {
        self.network(false, latency_ms).await;
    }

    async fn network(&self, offline: bool, latency_ms: u64) {
        let answer = self
            .command(
                "/chromium/network_conditions",
                json!({"network_conditions": {
                    "offline": offline, "latency": latency_ms,
                    "download_throughput": -1, "upload_throughput": -1,
                }}),
            )
            .await;
        assert!(answer.is_null(), "network conditions refused: {answer}");
    }

    /// Evaluates `script` until `done` holds for its value (5 s at most); returns that value.
    async fn wait_for(&self, script: &str, done: impl Fn(&Value) -> bool) -> Value {
        self.wait_for_within(script, Duration::from_secs(5), done)
            .await
    }

    /// The same, for at most `within`.
    async fn wait_for_within(
        &self,
        script: &str,
        within: Duration,
        done: impl Fn(&Value) -> bool,
    ) -> Value {
        let deadline = Instant::now() + within;
        loop {
            let value = self.eval(script).await;
            if done(&value) {
                return value;
            }
            assert!(
                Instant::now() < deadline,
                "`{script}` still gives {value} after {within:?}"
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    /// Waits until the page shows a task other than `previous`, ready for input.
    async fn wait_ready(&self, previous: Option<&str>) -> String {
        let deadline = Instant::now() + Duration::from_secs(20);
        loop {
            let state = self
                .eval(
                    "const c = document.querySelector('[data-task-id]');\
                     return [document.body.dataset.state || '', c ? c.dataset.taskId : ''];",
                )
                .await;
            let (page_state, task) = (
                state[0].as_str().unwrap_or(""),
                state[1].as_str().unwrap_or(""),
            );
            if page_state == "ready" && !task.is_empty() && Some(task) != previous {
                return task.to_string();
            }
            assert!(
                Instant::now() < deadline,
                "page never became ready with a new task (state {page_state:?}, task {task:?})"
            );
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }
}

const ARROW_LEFT: &str = "\u{E012}";
const ARROW_UP: &str = "\u{E013}";
const ARROW_RIGHT: &str = "\u{E014}";

/// How long a label may take to be stored after its key or tap.
const LABEL_WAIT: Duration = Duration::from_secs(10);

/// Waits until `count` labels of `experiment` are stored, for at most `within`; `what` names
/// the label in the failure.
async fn stored_labels(
    app: &TestApp,
    experiment: clicker::domain::ExperimentId,
    count: i64,
    within: Duration,
    what: &str,
) {
    let deadline = Instant::now() + within;
    while app.store().count_labels(experiment).await.unwrap() < count {
        assert!(
            Instant::now() < deadline,
            "{what} was not stored within {within:?}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// A server with `pairs` rendered pairs and a browser on /label, ready; with the task shown.
async fn label_page(pairs: usize) -> Option<(TestApp, Driver, String)> {
    let app = TestApp::spawn().await;
    for i in 0..pairs {
        app.seed_rendered_pair(i as f32 * 0.1).await;
    }
    let driver = Driver::start().await?;
    driver.goto(&format!("{}/label", app.url)).await;
    let shown = driver.wait_ready(None).await;
    Some((app, driver, shown))
}

#[tokio::test]
async fn arrow_keys_on_the_label_page_store_labels() {
    let Some((app, driver, first)) = label_page(3).await else {
        return;
    };
    let mut shown = first;
    let mut expected = Vec::new();
    for (key, choice) in [
        (ARROW_LEFT, "left"),
        (ARROW_RIGHT, "right"),
        (ARROW_UP, "equal"),
    ] {
        driver.press(key).await;
        expected.push((shown.clone(), choice));
        let (first, count) = (clicker::domain::ExperimentId(1), expected.len() as i64);
        stored_labels(
            &app,
            first,
            count,
            LABEL_WAIT,
            &format!("the label for {choice}"),
        )
        .await;
        if expected.len() < 3 {
            shown = driver.wait_ready(Some(&shown)).await;
        }
    }
    let labels = app
        .store()
        .labels_after(clicker::domain::ExperimentId(1), 0, 10)
        .await
        .unwrap();
    let stored: Vec<(String, &str)> = labels
        .iter()
        .map(|l| (l.task_id.0.to_string(), l.choice.as_str()))
        .collect();
    let expected: Vec<(String, &str)> = expected.into_iter().collect();
    assert_eq!(stored, expected);
    // A pair takes answers only once it has been on screen for 0.4 s (MIN_VIEW_MS in
    // static/label.js), and its response time counts from when it was shown.
    let times: Vec<Option<i64>> = labels.iter().map(|l| l.response_ms).collect();
    assert!(
        times.iter().all(|ms| ms.is_some_and(|ms| ms >= 400)),
        "response times under the 0.4 s a pair is shown before it takes answers: {times:?}"
    );
}

#[tokio::test]
async fn space_on_a_focused_answer_button_answers_with_it_and_the_focus_stays_for_the_next_pair() {
    let Some((app, driver, first)) = label_page(3).await else {
        return;
    };
    // A keyboard or switch user: Tab to "Right", then Space (the page's pause key elsewhere).
    driver
        .eval("document.querySelector('[data-choice=\"right\"]').focus(); return null;")
        .await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    driver.press(" ").await;
    let experiment = clicker::domain::ExperimentId(1);
    stored_labels(
        &app,
        experiment,
        1,
        LABEL_WAIT,
        "the label given with Space",
    )
    .await;
    let labels = app.store().labels_after(experiment, 0, 10).await.unwrap();
    assert_eq!(
        (labels[0].task_id.0.to_string(), labels[0].choice.as_str()),
        (first.clone(), "right")
    );
    let second = driver.wait_ready(Some(&first)).await;
    let focused = driver
        .eval("const a = document.activeElement; return a && a.dataset ? a.dataset.choice || a.tagName : null;")
        .await;
    assert_eq!(focused, "right", "the focus left the answer button");
    // The clips still play: Space answered, it did not pause.
    let paused = driver
        .eval("return document.querySelector('[data-control=\"pause\"]').textContent;")
        .await;
    assert_eq!(paused, "Pause");
    // Enter on it again answers the second pair.
    tokio::time::sleep(Duration::from_millis(500)).await;
    driver.press("\u{E007}").await;
    stored_labels(
        &app,
        experiment,
        2,
        LABEL_WAIT,
        "the label given with Enter",
    )
    .await;
    let labels = app.store().labels_after(experiment, 0, 10).await.unwrap();
    assert_eq!(labels[1].task_id.0.to_string(), second);
    assert_eq!(labels[1].choice.as_str(), "right");
}

#[tokio::test]
async fn a_keyboard_user_who_skips_a_pair_keeps_the_focus_on_skip_for_the_next() {
    let Some((_app, driver, first)) = label_page(3).await else {
        return;
    };
    driver
        .eval("document.getElementById('skip').focus(); return null;")
        .await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    driver.press("\u{E007}").await;
    driver.wait_ready(Some(&first)).await;
    let focused = driver
        .eval("const a = document.activeElement; return a ? a.id || a.tagName : null;")
        .await;
    assert_eq!(focused, "skip", "the focus fell off the page after a skip");
}

#[tokio::test]
async fn letter_shortcuts_can_be_turned_off_and_stay_off_while_the_arrows_still_answer() {
    let Some((app, driver, first)) = label_page(3).await else {
        return;
    };
    // Speech input or a screen reader's browse mode would send "k" as a skip.
    driver
        .eval("document.getElementById('letter-keys').scrollIntoView({block: 'center'}); return null;")
        .await;
    driver.click("#letter-keys").await;
    let toggle = "const t = document.getElementById('letter-keys'); \
                  return t.textContent + '|' + t.getAttribute('aria-pressed');";
    assert_eq!(driver.eval(toggle).await, "Letter keys: off|false");
    driver.press("k").await;
    tokio::time::sleep(Duration::from_millis(800)).await;
    let shown = driver
        .eval("return document.getElementById('label-app').dataset.taskId;")
        .await;
    assert_eq!(shown, first, "k skipped the pair with letter keys off");
    driver.press(ARROW_LEFT).await;
    stored_labels(
        &app,
        clicker::domain::ExperimentId(1),
        1,
        LABEL_WAIT,
        "the arrow's label",
    )
    .await;
    // Remembered on the device.
    driver.goto(&format!("{}/label", app.url)).await;
    driver.wait_ready(None).await;
    assert_eq!(driver.eval(toggle).await, "Letter keys: off|false");
}

#[tokio::test]
async fn after_a_mouse_click_on_an_answer_space_pauses_the_next_pair_and_answers_nothing() {
    let Some((app, driver, first)) = label_page(3).await else {
        return;
    };
    tokio::time::sleep(Duration::from_millis(500)).await;
    driver.click(".choice-left").await;
    let experiment = clicker::domain::ExperimentId(1);
    stored_labels(&app, experiment, 1, LABEL_WAIT, "the clicked label").await;
    driver.wait_ready(Some(&first)).await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    driver.press(" ").await;
    let paused = driver
        .wait_for(
            "return document.querySelector('[data-control=\"pause\"]').textContent;",
            |text| text == "Play",
        )
        .await;
    assert_eq!(paused, "Play");
    tokio::time::sleep(Duration::from_millis(500)).await;
    assert_eq!(
        app.store().count_labels(experiment).await.unwrap(),
        1,
        "Space answered the pair after a click"
    );
}

#[tokio::test]
async fn a_label_says_how_long_its_pair_stood_paused_and_its_slowest_speed() {
    let Some((app, driver, _first)) = label_page(2).await else {
        return;
    };
    // Slowed to 0.5×, paused for about 0.8 s, played again, then answered.
    driver.press("s").await;
    driver.press(" ").await;
    tokio::time::sleep(Duration::from_millis(800)).await;
    driver.press(" ").await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    driver.press(ARROW_LEFT).await;
    let experiment = clicker::domain::ExperimentId(1);
    stored_labels(&app, experiment, 1, LABEL_WAIT, "the label").await;
    let labels = app
        .store()
        .labels_with_truth_after(experiment, 0, 10)
        .await
        .unwrap();
    let playback = labels[0].playback;
    assert_eq!(playback.slowest_speed, Some(0.5), "{playback:?}");
    let paused = playback.paused_ms.expect("paused time reported");
    assert!((700..=3000).contains(&paused), "{playback:?}");
    let response = labels[0].label.response_ms.expect("response time");
    assert!(paused < response, "{playback:?} within {response} ms");
}

#[tokio::test]
async fn once_the_experiment_takes_no_more_labels_the_label_page_says_so() {
    let Some((app, driver, _shown)) = label_page(1).await else {
        return;
    };
    let experiment = clicker::domain::ExperimentId(1);
    driver.press(ARROW_LEFT).await;
    stored_labels(&app, experiment, 1, LABEL_WAIT, "the label").await;
    // Paused, then finished: where it said it waits for clips, why none comes (it asks
    // every 2 s).
    app.store()
        .set_experiment_status(experiment, clicker::store::ExperimentStatus::Paused, None)
        .await
        .unwrap();
    shows(
        &driver,
        "waiting",
        "Experiment 1 is paused by its researcher; pairs come again when it resumes",
    )
    .await;
    finish_and_see_why(
        &app,
        &driver,
        experiment,
        "waiting",
        "experiment 1 is finished: it takes no more labels",
    )
    .await;
}

/// Waits until the page's element `id` is shown saying `says`.
async fn shows(driver: &Driver, id: &str, says: &str) {
    driver
        .wait_for(
            &format!(
                "const e = document.getElementById('{id}'); return [e.hidden, e.textContent];"
            ),
            |v| v[0] == Value::Bool(false) && v[1].as_str().is_some_and(|t| t.contains(says)),
        )
        .await;
}

/// Marks `experiment` finished, then waits until the page's element `id` is shown saying
/// `says`.
async fn finish_and_see_why(
    app: &TestApp,
    driver: &Driver,
    experiment: clicker::domain::ExperimentId,
    id: &str,
    says: &str,
) {
    app.store()
        .set_experiment_status(experiment, clicker::store::ExperimentStatus::Finished, None)
        .await
        .unwrap();
    shows(driver, id, says).await;
}

#[tokio::test]
async fn a_double_click_on_an_answer_stores_one_label_not_one_for_the_next_pair_too() {
    // Pairs for five tries (two each at most): a try needs its second click within the next
    // pair's first 0.4 s, which a loaded machine may miss.
    let Some((app, driver, first)) = label_page(12).await else {
        return;
    };
    let experiment = clicker::domain::ExperimentId(1);
    // When each pair began to take answers, by task id, on the page's clock.
    driver
        .eval(
            "window.readyAt = {}; const app = document.getElementById('label-app');\
             new MutationObserver(() => { if (document.body.dataset.state === 'ready') \
               window.readyAt[app.dataset.taskId] = performance.now(); })\
             .observe(document.body, {attributes: true, attributeFilter: ['data-state']});\
             return true;",
        )
        .await;
    let page = "return [document.body.dataset.state || '', \
                document.getElementById('label-app').dataset.taskId || ''];";
    let mut shown = first;
    for _ in 0..5 {
        // The first click answers the pair on screen; the next pair, loaded meanwhile,
        // replaces it as soon as the answer is in.
        let before = app.store().count_labels(experiment).await.unwrap();
        driver.click(".choice-left").await;
        stored_labels(
            &app,
            experiment,
            before + 1,
            LABEL_WAIT,
            "the first click's label",
        )
        .await;
        let deadline = Instant::now() + Duration::from_secs(20);
        let (state, next) = loop {
            let seen = driver.eval(page).await;
            let (state, task) = (
                seen[0].as_str().unwrap_or(""),
                seen[1].as_str().unwrap_or(""),
            );
            if !task.is_empty() && task != shown {
                break (state.to_string(), task.to_string());
            }
            assert!(Instant::now() < deadline, "the next pair never showed");
            tokio::time::sleep(Duration::from_millis(10)).await;
        };
        // The second click lands at once on the new pair, as a double-click's would.
        if state == "showing" {
            driver.click(".choice-left").await;
            let when = driver
                .eval(&format!(
                    "return [performance.now(), window.readyAt[{next:?}] ?? null];"
                ))
                .await;
            // Before the pair took answers (or it never did): a real test of the guard.
            let in_time = when[1]
                .as_f64()
                .is_none_or(|ready| ready > when[0].as_f64().unwrap());
            if in_time {
                tokio::time::sleep(Duration::from_millis(500)).await;
                let labels = app.store().labels_after(experiment, 0, 20).await.unwrap();
                assert_eq!(
                    labels.len() as i64,
                    before + 1,
                    "the second click landed on a pair nobody had seen"
                );
                assert_eq!(
                    driver.eval(page).await,
                    json!(["ready", next]),
                    "the new pair is still on screen, now taking answers"
                );
                // Once it has been on screen for 0.4 s, a click answers it.
                driver.click(".choice-left").await;
                stored_labels(
                    &app,
                    experiment,
                    before + 2,
                    LABEL_WAIT,
                    "the later click's label",
                )
                .await;
                let labels = app.store().labels_after(experiment, 0, 20).await.unwrap();
                let last = labels.last().expect("a label");
                assert_eq!(
                    (last.task_id.0.to_string(), last.choice.as_str()),
                    (next, "left")
                );
                return;
            }
        }
        // This machine took over 0.4 s to click (the click may have answered the pair,
        // rightly): try again on the pair after it.
        tokio::time::sleep(Duration::from_millis(500)).await;
        shown = driver.wait_ready(None).await;
    }
    panic!("no try clicked a new pair before it took answers (it waits 0.4 s for them)");
}

/// A pair in experiment 1 whose clips answer 404 (as a clip the browser cannot load would
/// fail).
async fn seed_pair_whose_clips_do_not_load(app: &TestApp) -> clicker::domain::TaskId {
    let env = clicker::sim::make("cartpole").expect("cartpole");
    let states: Vec<Vec<f32>> = (0..20).map(|t| vec![0.05 * t as f32, 0.0]).collect();
    let (w, h) = (
        clicker::render::DEFAULT_WIDTH,
        clicker::render::DEFAULT_HEIGHT,
    );
    let (_, meta) = clicker::render::render_filmstrip(env.as_ref(), &states, w, h).expect("clip");
    let experiment = clicker::domain::ExperimentId(1);
    let mut ids = Vec::new();
    for _ in 0..2 {
        let data = json!({
            "env_seed": 1, "start_step": 0, "policy_version": 0,
            "observations": vec![vec![0.0f32; 4]; 20], "actions": vec![vec![1.0f32]; 20],
            "true_rewards": vec![1.0f32; 20], "render_states": states,
        });
        let segment = clicker::store::NewSegment {
            policy_version: 0,
            env_seed: 1,
            start_step: 0,
            length: 20,
            data_json: data.to_string(),
            true_return: 20.0,
            // Not a clip file's name: /clips/missing.png is 404.
            clip_key: "missing".into(),
            clip_meta_json: serde_json::to_string(&meta).expect("meta"),
        };
        ids.push(
            app.store()
                .insert_segment(experiment, &segment)
                .await
                .expect("segment"),
        );
    }
    app.store()
        .insert_pair_task(experiment, ids[0], ids[1], 0.0, 1)
        .await
        .expect("task")
}

#[tokio::test]
async fn a_pair_whose_clips_do_not_load_is_skipped_and_the_next_pair_shown() {
    let app = TestApp::spawn().await;
    // Handed out first (the older task), and it would come back to its holder first.
    let broken = seed_pair_whose_clips_do_not_load(&app).await;
    let good = app.seed_rendered_pair(0.0).await;
    let Some(driver) = Driver::start().await else {
        return;
    };
    driver.goto(&format!("{}/label", app.url)).await;
    let shown = driver.wait_ready(None).await;
    assert_eq!(shown, good.0.to_string(), "the pair that loads is shown");
    driver.press(ARROW_LEFT).await;
    let experiment = clicker::domain::ExperimentId(1);
    stored_labels(&app, experiment, 1, LABEL_WAIT, "the label").await;
    let labels = app.store().labels_after(experiment, 0, 10).await.unwrap();
    assert_eq!(labels[0].task_id, good);
    // The page gave the broken pair back (a skip), so another trainer may try it, and it
    // does not ask for it again: it waits for another pair.
    let other = app.new_trainer("Bo").await;
    let next: Value = app.get_json("/api/v1/tasks/next", Some(&other)).await;
    assert_eq!(next["id"], broken.0, "the lease was given back");
    tokio::time::sleep(Duration::from_secs(3)).await;
    let state = driver
        .eval("return [document.body.dataset.state, document.getElementById('label-app').dataset.taskId];")
        .await;
    assert_eq!(state, json!(["waiting", ""]));
}

#[tokio::test]
async fn while_the_server_cannot_be_reached_the_label_page_says_it_is_retrying() {
    let app = TestApp::spawn().await;
    let Some(driver) = Driver::start().await else {
        return;
    };
    driver.goto(&format!("{}/label", app.url)).await;
    shows(&driver, "waiting", "Waiting for the next clips").await;
    driver.set_offline(true).await;
    shows(&driver, "waiting", "Connection trouble — retrying…").await;
    // Back online: it asks again at once, not at the end of its backoff.
    driver.set_offline(false).await;
    shows(&driver, "waiting", "Waiting for the next clips").await;
}

/// How long the pages stay offline, and how soon after the network is back what waited must
/// be stored. Their backoff has reached its 15 s ceiling by then: /label tries at 0, 0.5, 1.5,
/// 3.5, 7.5, 15.5 and next at 30.5 s after the answer; /watch, which sends on a 1 s tick,
/// tries by 1, 3, 6, 11 and 20 s at the latest after it went offline, and next no sooner than
/// 30 s. Back online at 20–21 s, the next try is 9 s or more away, so a save within 6 s (time for
/// a loaded machine) shows they send when the browser says it is back online, not on a retry.
const OFFLINE: Duration = Duration::from_secs(20);
const BACK_ONLINE: Duration = Duration::from_secs(6);

#[tokio::test]
async fn a_label_given_while_the_network_is_down_is_saved_once_it_is_back() {
    let Some((app, driver, shown)) = label_page(2).await else {
        return;
    };
    driver.set_offline(true).await;
    driver.press(ARROW_LEFT).await;
    driver
        .wait_for(
            "return document.getElementById('saving').textContent;",
            |saving| saving.as_str().is_some_and(|s| s.contains("retrying")),
        )
        .await;
    tokio::time::sleep(OFFLINE).await;
    let experiment = clicker::domain::ExperimentId(1);
    assert_eq!(app.store().count_labels(experiment).await.unwrap(), 0);
    let pending = driver
        .eval("return localStorage.getItem('clicker.pendingLabel');")
        .await;
    assert!(
        pending.as_str().is_some_and(|p| p.contains("\"left\"")),
        "the answer waits in localStorage: {pending}"
    );

    driver.set_offline(false).await;
    let what = "the label given offline, once the network is back,";
    stored_labels(&app, experiment, 1, BACK_ONLINE, what).await;
    driver.wait_ready(Some(&shown)).await;
    let labels = app.store().labels_after(experiment, 0, 10).await.unwrap();
    assert_eq!(labels.len(), 1, "saved once, however many tries it took");
    assert_eq!(
        (labels[0].task_id.0.to_string(), labels[0].choice.as_str()),
        (shown, "left")
    );
}

#[tokio::test]
async fn a_prolific_participant_joins_reads_the_instructions_labels_to_the_quota_and_gets_the_code()
{
    prolific_visit(Device::Laptop).await;
}

#[tokio::test]
async fn a_prolific_participant_on_a_phone_does_the_same_by_tapping_on_pages_that_fit_the_screen() {
    prolific_visit(Device::Phone).await;
}

#[tokio::test]
async fn a_participant_on_the_label_page_when_the_study_fills_up_is_taken_to_the_code_for_their_work(
) {
    use clicker::config::ExperimentConfig;
    let app = TestApp::spawn().await;
    let invite = study_of_three_pairs(
        &app,
        ExperimentConfig {
            quota: Some(3),
            total_labels: Some(1),
            completion_code: Some("FILLEDUP1".into()),
            ..Default::default()
        },
    )
    .await;
    let Some(driver) = Driver::start().await else {
        return;
    };
    driver
        .goto(&format!(
            "{}{}?PROLIFIC_PID=70c1d2e3f4a5b60718293a4d",
            app.url,
            invite.join_path()
        ))
        .await;
    let mut shown = driver.wait_ready(None).await;
    // One answer of the three asked for fills the study's one label; the pair the page
    // fetched ahead is in the participant's hands and may still be answered. Then no pair
    // comes, and the page goes to /done by itself.
    driver.press(ARROW_LEFT).await;
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        let now = driver
            .eval(
                "const c = document.getElementById('completion-code'); \
                 const t = document.querySelector('[data-task-id]'); \
                 return [c ? 'done' : (document.body.dataset.state || ''), t ? t.dataset.taskId : ''];",
            )
            .await;
        if now[0] == "done" {
            break;
        }
        if now[0] == "ready" && now[1].as_str().is_some_and(|t| !t.is_empty() && t != shown) {
            shown = now[1].as_str().unwrap_or_default().to_string();
            tokio::time::sleep(Duration::from_millis(500)).await;
            driver.press(ARROW_LEFT).await;
        }
        assert!(
            Instant::now() < deadline,
            "the page never went to /done: {now}"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let (code, _) = completion_page(&driver).await;
    assert_eq!(code, "FILLEDUP1");
    let note = driver
        .eval("const n = document.getElementById('note'); return n ? n.textContent : '';")
        .await;
    assert!(
        note.as_str()
            .unwrap_or("")
            .contains("all the answers it needs"),
        "{note}"
    );
}

/// A study made with `config`, three rendered pairs queued in it, and its invite.
async fn study_of_three_pairs(
    app: &TestApp,
    config: clicker::config::ExperimentConfig,
) -> clicker::http::CreatedInvite {
    let experiment = app
        .app
        .state
        .create_experiment(&clicker::http::CreateExperiment {
            name: "prolific study".into(),
            env: "cartpole".into(),
            config,
        })
        .await
        .expect("experiment");
    for i in 0..3 {
        app.seed_rendered_pair_in(experiment.id, i as f32 * 0.1)
            .await;
    }
    app.app
        .state
        .create_invite(experiment.id, &clicker::http::CreateInvite::default())
        .await
        .expect("invite")
}

/// How a trainer answers: keys on a laptop's window, taps on a phone's touch screen.
#[derive(Clone, Copy, PartialEq)]
enum Device {
    Laptop,
    Phone,
}

/// The completion code once the page shows one (within 20 s), and the href of its link
/// back to the platform ('' for none).
async fn completion_page(driver: &Driver) -> (Value, Value) {
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        let code = driver
            .eval(
                "const c = document.getElementById('completion-code'); \
                 return c ? c.textContent.trim() : '';",
            )
            .await;
        if code.as_str().is_some_and(|c| !c.is_empty()) {
            let back = driver
                .eval("const a = document.getElementById('return'); return a ? a.href : '';")
                .await;
            return (code, back);
        }
        assert!(
            Instant::now() < deadline,
            "the completion page never showed a code"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// A participant's whole visit: the study link with Prolific's parameters, the
/// instructions, two labels (the quota), the completion code and the link back.
async fn prolific_visit(device: Device) {
    use clicker::config::ExperimentConfig;
    let app = TestApp::spawn().await;
    let invite = study_of_three_pairs(
        &app,
        ExperimentConfig {
            quota: Some(2),
            completion_code: Some("CLICK2DONE".into()),
            instructions: "Pick the clip where the **pole stays up** longer.".into(),
            ..Default::default()
        },
    )
    .await;
    let started = match device {
        Device::Laptop => Driver::start().await,
        Device::Phone => Driver::start_phone().await,
    };
    let Some(driver) = started else {
        return;
    };
    driver
        .goto(&format!(
            "{}{}?PROLIFIC_PID=60a1b2c3d4e5f60718293a4b&STUDY_ID=s1&SESSION_ID=x9",
            app.url,
            invite.join_path()
        ))
        .await;
    let text = driver
        .eval("return document.getElementById('instructions').innerHTML;")
        .await;
    assert!(
        text.as_str()
            .unwrap_or("")
            .contains("<strong>pole stays up</strong>"),
        "instructions come first: {text}"
    );
    let first = if device == Device::Phone {
        assert_fits_the_phone(&driver, "the instructions", &[("#start", 44.0)]).await;
        driver.tap("#start").await;
        let first = driver.wait_ready(None).await;
        driver.tap(".choice-left").await;
        first
    } else {
        driver
            .eval("document.getElementById('start').click(); return null;")
            .await;
        let first = driver.wait_ready(None).await;
        driver.press(ARROW_LEFT).await;
        first
    };
    driver.wait_ready(Some(&first)).await;
    match device {
        Device::Phone => driver.tap(".choice-right").await,
        Device::Laptop => driver.press(ARROW_RIGHT).await,
    }
    let (code, back) = completion_page(&driver).await;
    assert_eq!(code, "CLICK2DONE");
    if device == Device::Phone {
        assert_fits_the_phone(
            &driver,
            "the completion page",
            &[("#completion-code", 20.0), ("#return", 20.0)],
        )
        .await;
    }
    assert_eq!(
        back,
        "https://app.prolific.com/submissions/complete?cc=CLICK2DONE"
    );
    let stats = app
        .store()
        .trainer_stats(invite.invite.experiment_id)
        .await
        .unwrap();
    assert_eq!(stats.len(), 1);
    assert_eq!(stats[0].labels, 2);
    assert_eq!(
        stats[0].external_id.as_deref(),
        Some("60a1b2c3d4e5f60718293a4b")
    );
    assert!(stats[0].completed_at.is_some());
}

/// A participant of a study of good / bad presses: the study link, /watch, a press, the
/// watch quota (two 2 s clips), then the completion page with its code.
#[tokio::test]
async fn a_prolific_participant_watches_for_the_watch_quota_and_gets_the_code() {
    use clicker::config::{ExperimentConfig, FeedbackMode};
    use clicker::http::{CreateExperiment, CreateInvite};
    let app = TestApp::spawn().await;
    let experiment = app
        .app
        .state
        .create_experiment(&CreateExperiment {
            name: "prolific watch study".into(),
            env: "cartpole".into(),
            config: ExperimentConfig {
                feedback: FeedbackMode::Evaluative,
                watch_quota_seconds: Some(4.0),
                completion_code: Some("W4TCH2DONE".into()),
                ..Default::default()
            },
        })
        .await
        .expect("experiment")
        .id;
    // Two clips of 20 frames at 10 fps, 2 s each: the quota is both, played in turn.
    let (first, _) = app.seed_watch_clip(experiment, 1, 10.0).await;
    app.seed_watch_clip(experiment, 1, 10.0).await;
    let invite = app
        .app
        .state
        .create_invite(experiment, &CreateInvite::default())
        .await
        .expect("invite");
    let Some(driver) = Driver::start().await else {
        return;
    };
    driver
        .goto(&format!(
            "{}{}?PROLIFIC_PID=70b1c2d3e4f5a60718293a4c&STUDY_ID=s2&SESSION_ID=y1",
            app.url,
            invite.join_path()
        ))
        .await;
    // No instructions: the link leads straight to /watch, which says how long is asked.
    let deadline = Instant::now() + Duration::from_secs(15);
    while watch_probe(&driver).await.1 != first.to_string() {
        assert!(
            Instant::now() < deadline,
            "the page never played the first clip"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let shown = driver
        .eval("return document.getElementById('watched').textContent;")
        .await;
    assert!(
        shown
            .as_str()
            .is_some_and(|t| t.ends_with("of 0:04 watched")),
        "{shown}"
    );
    driver.press("g").await;
    let (code, back) = completion_page(&driver).await;
    assert_eq!(code, "W4TCH2DONE");
    assert_eq!(
        back,
        "https://app.prolific.com/submissions/complete?cc=W4TCH2DONE"
    );
    assert_eq!(stored_presses(&app, experiment, 1).await.len(), 1);
    let stats = app.store().trainer_stats(experiment).await.unwrap();
    assert_eq!(stats.len(), 1);
    assert!(stats[0].completed_at.is_some());
}

#[tokio::test]
async fn uploaded_webm_clips_play_frame_by_frame_and_take_a_label() {
    let app = TestApp::spawn().await;
    let created: Value = app
        .post_json(
            "/api/v1/experiments",
            Some(common::ADMIN_TOKEN),
            &json!({"name": "videos", "env": "external"}),
        )
        .await
        .json()
        .await
        .unwrap();
    let id = created["id"].as_i64().unwrap();
    let webm = include_bytes!("fixtures/bars.webm");
    for _ in 0..2 {
        let boundary = "b0undary";
        let mut body = format!(
            "--{boundary}\r\nContent-Disposition: form-data; name=\"clip\"; filename=\"c.webm\"\r\n\r\n"
        )
        .into_bytes();
        body.extend_from_slice(webm);
        body.extend_from_slice(
            format!(
                "\r\n--{boundary}\r\nContent-Disposition: form-data; name=\"meta\"\r\n\r\n\
                 {{\"frames\":10,\"fps\":10,\"width\":64,\"height\":48}}\r\n--{boundary}--\r\n"
            )
            .as_bytes(),
        );
        let response = app
            .http
            .post(format!("{}/api/v1/experiments/{id}/segments", app.url))
            .bearer_auth(common::ADMIN_TOKEN)
            .header(
                "content-type",
                format!("multipart/form-data; boundary={boundary}"),
            )
            .body(body)
            .send()
            .await
            .unwrap();
        assert_eq!(response.status(), reqwest::StatusCode::CREATED);
    }
    let Some(driver) = Driver::start().await else {
        return;
    };
    driver
        .goto(&format!("{}/label?experiment={id}", app.url))
        .await;
    driver.wait_ready(None).await;
    // The clock moves through the video's frames, and what is drawn is the video (ffmpeg's
    // test pattern: bright, coloured), not a blank canvas.
    let deadline = Instant::now() + Duration::from_secs(15);
    let mut frames_seen = std::collections::HashSet::new();
    loop {
        let probe = driver
            .eval(
                "const c = document.getElementById('clip-left'); \
                 const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data; \
                 let lit = 0; for (let i = 0; i < d.length; i += 4) { if (d[i] + d[i+1] + d[i+2] > 150) lit++; } \
                 return [document.getElementById('label-app').dataset.frame, lit, c.width];",
            )
            .await;
        let frame = probe[0].as_str().unwrap_or("").to_string();
        let lit = probe[1].as_u64().unwrap_or(0);
        assert_eq!(probe[2], 64, "the canvas takes the video's size");
        if lit > 500 {
            frames_seen.insert(frame);
        }
        if frames_seen.len() >= 3 {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "the video never played: frames drawn {frames_seen:?}, lit pixels {lit}"
        );
        tokio::time::sleep(Duration::from_millis(60)).await;
    }
    driver.press(ARROW_LEFT).await;
    let experiment = clicker::domain::ExperimentId(id);
    stored_labels(&app, experiment, 1, LABEL_WAIT, "the label").await;
}

/// The watch page's state and the frame its canvas shows: (state, clip, frame).
async fn watch_probe(driver: &Driver) -> (String, String, Option<i64>) {
    let probe = driver
        .eval(
            "const c = document.getElementById('watch-canvas');\
             return [document.body.dataset.state || '', c.dataset.clip || '', c.dataset.frame || ''];",
        )
        .await;
    let text = |i: usize| probe[i].as_str().unwrap_or("").to_string();
    (text(0), text(1), text(2).parse().ok())
}

/// The watch page's count of presses saved and pending, and its queue in localStorage.
const SYNC: &str = "return document.getElementById('sync').textContent;";
const WATCH_QUEUE: &str = "return localStorage.getItem('clicker.watch.queue');";

/// Opens /watch and waits until it plays `clip`; returns the first frame seen.
async fn play_watch(
    driver: &Driver,
    app: &TestApp,
    experiment: clicker::domain::ExperimentId,
    clip: clicker::domain::WatchClipId,
) -> i64 {
    driver
        .goto(&format!("{}/watch?experiment={experiment}", app.url))
        .await;
    let deadline = Instant::now() + Duration::from_secs(15);
    loop {
        let (state, shown, frame) = watch_probe(driver).await;
        if state == "playing" && shown == clip.to_string() {
            if let Some(frame) = frame {
                return frame;
            }
        }
        assert!(
            Instant::now() < deadline,
            "the page never played the clip (state {state:?}, clip {shown:?})"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// A server with an evaluative experiment and one clip of three 20-frame segments at `fps`,
/// and a browser on /watch playing it.
struct Watching {
    app: TestApp,
    experiment: clicker::domain::ExperimentId,
    clip: clicker::domain::WatchClipId,
    frames: i64,
    driver: Driver,
    /// The first frame the page was seen to show.
    first: i64,
}

impl Watching {
    async fn start(fps: f64) -> Option<Watching> {
        use clicker::config::FeedbackMode;
        let app = TestApp::spawn().await;
        let experiment = app.experiment_with("watch", FeedbackMode::Evaluative).await;
        let (clip, frames) = app.seed_watch_clip(experiment, 3, fps).await;
        let driver = Driver::start().await?;
        let first = play_watch(&driver, &app, experiment, clip).await;
        Some(Watching {
            app,
            experiment,
            clip,
            frames,
            driver,
            first,
        })
    }
}

/// Waits until `count` presses of `experiment` are stored; returns them.
async fn stored_presses(
    app: &TestApp,
    experiment: clicker::domain::ExperimentId,
    count: usize,
) -> Vec<clicker::store::PressRow> {
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let rows = app.store().presses_after(experiment, 0, 10).await.unwrap();
        if rows.len() >= count {
            return rows;
        }
        assert!(
            Instant::now() < deadline,
            "only {} of {count} presses were stored",
            rows.len()
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

#[tokio::test]
async fn good_and_bad_keys_on_the_watch_page_store_the_frame_on_screen() {
    // Three segments of 20 frames at 10 fps: 6 s of play at 1×, 24 s once slowed to 0.25×.
    let Some(Watching {
        app,
        experiment,
        clip,
        frames,
        driver,
        first,
    }) = Watching::start(10.0).await
    else {
        return;
    };
    driver.press("s").await;
    driver.press("s").await;
    let speed = driver
        .eval("return document.getElementById('speed').textContent;")
        .await;
    assert_eq!(speed, "0.25×");

    // Playing: the stored frame is the one on screen between the two readings.
    let (_, _, before) = watch_probe(&driver).await;
    driver.press("g").await;
    let (_, _, after) = watch_probe(&driver).await;
    let (before, after) = (before.unwrap(), after.unwrap());
    assert!(
        first <= before && before <= after && after < frames,
        "the clock moves forward within the clip: {first} ≤ {before} ≤ {after} < {frames}"
    );
    let toast = driver
        .eval("return document.getElementById('toast').textContent;")
        .await;
    assert_eq!(toast, "+1 Good", "the press is acknowledged at once");
    let rows = stored_presses(&app, experiment, 1).await;
    assert_eq!(rows[0].clip_id, clip);
    assert_eq!((rows[0].word.as_str(), rows[0].value), ("good", 1.0));
    assert!(
        (before - 1..=after + 1).contains(&rows[0].frame),
        "stored frame {} outside [{before} − 1, {after} + 1]",
        rows[0].frame
    );
    assert_eq!(rows[0].display_fps, 2.5);
    assert!(rows[0].client_at_ms.is_some_and(|t| t > 1_600_000_000_000));

    // Paused: exactly the frame on screen.
    driver.press(" ").await;
    let (state, _, _) = watch_probe(&driver).await;
    assert_eq!(state, "paused");
    let (_, _, held) = watch_probe(&driver).await;
    let held = held.unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert_eq!(
        watch_probe(&driver).await.2,
        Some(held),
        "a paused clip holds its frame"
    );
    driver.press("b").await;
    let rows = stored_presses(&app, experiment, 2).await;
    assert_eq!((rows[1].word.as_str(), rows[1].value), ("bad", -1.0));
    assert!(
        (held - 1..=held + 1).contains(&rows[1].frame),
        "stored frame {} while paused at {held}",
        rows[1].frame
    );
    driver.wait_for(SYNC, |sync| sync == "2 saved").await;
    // How far the trainer watched went with the presses.
    let views = app.store().watch_views(experiment).await.unwrap();
    assert_eq!(views.len(), 1);
    assert!(views[0].2 > held, "{views:?}");
}

/// An external experiment taking presses, with one uploaded watch clip of `frames` frames
/// at 25 fps: the experiment's id and the clip's.
async fn client_watch_clip(app: &TestApp, frames: u32) -> (i64, clicker::domain::WatchClipId) {
    use serde_json::{json, Value};
    let made: Value = app
        .post_json(
            "/api/v1/experiments",
            Some(common::ADMIN_TOKEN),
            &json!({"name": "robot", "env": "external", "config": {"feedback": "evaluative"}}),
        )
        .await
        .json()
        .await
        .unwrap();
    let id = made["id"].as_i64().expect("experiment id");
    let uploaded: Value = app
        .upload_clip(
            id,
            "watch-clips",
            common::ADMIN_TOKEN,
            &common::gif(frames, 48),
            None,
        )
        .await
        .json()
        .await
        .unwrap();
    let clip = clicker::domain::WatchClipId(uploaded["clip_id"].as_i64().expect("clip id"));
    (id, clip)
}

#[tokio::test]
async fn a_clip_a_client_uploaded_plays_on_the_watch_page_and_a_key_stores_the_frame_on_screen() {
    use serde_json::Value;
    let app = TestApp::spawn().await;
    // 120 frames at the GIF's 25 fps: 4.8 s at 1×, 19.2 s once slowed to 0.25×.
    let (id, clip) = client_watch_clip(&app, 120).await;
    let Some(driver) = Driver::start().await else {
        return;
    };
    let experiment = clicker::domain::ExperimentId(id);
    play_watch(&driver, &app, experiment, clip).await;
    driver.press("s").await;
    driver.press("s").await;
    let (_, _, before) = watch_probe(&driver).await;
    driver.press("b").await;
    let (_, _, after) = watch_probe(&driver).await;
    let (before, after) = (before.unwrap(), after.unwrap());
    let rows = stored_presses(&app, experiment, 1).await;
    assert_eq!(rows[0].clip_id, clip);
    assert_eq!((rows[0].word.as_str(), rows[0].value), ("bad", -1.0));
    assert!(
        (before - 1..=after + 1).contains(&rows[0].frame),
        "stored frame {} outside [{before} − 1, {after} + 1]",
        rows[0].frame
    );
    assert_eq!(rows[0].display_fps, 6.25, "25 fps at 0.25×");
    // The client reads it back with the id its upload was answered with.
    let presses: Value = app
        .get_json(
            &format!("/api/v1/experiments/{id}/presses"),
            Some(common::ADMIN_TOKEN),
        )
        .await;
    assert_eq!(presses["presses"][0]["clip_id"], clip.0);
    assert_eq!(presses["presses"][0]["frame"], rows[0].frame);
}

#[tokio::test]
async fn when_a_clients_clips_run_out_the_watch_page_says_they_come_from_its_program() {
    let app = TestApp::spawn().await;
    // 10 frames at 25 fps: over in 0.4 s, and nothing comes after it.
    let (id, clip) = client_watch_clip(&app, 10).await;
    let Some(driver) = Driver::start().await else {
        return;
    };
    play_watch(&driver, &app, clicker::domain::ExperimentId(id), clip).await;
    let note = driver
        .wait_for(
            "const n = document.getElementById('note'); return n.hidden ? '' : n.textContent;",
            |v| {
                v.as_str()
                    .is_some_and(|t| t.contains("researcher's own program"))
            },
        )
        .await;
    assert!(
        note.as_str().unwrap().contains("replays meanwhile"),
        "{note}"
    );
}

#[tokio::test]
async fn with_the_worker_running_the_watch_page_plays_each_clip_of_the_episode_in_turn() {
    use clicker::config::{EvaluativeConfig, ExperimentConfig, FeedbackMode};
    // The default experiment, TAMER on presses, with its worker: 6 s clips of 45 frames,
    // longer than the lead, so each is made from the page's reports while the one before
    // plays (as it nears its end).
    let app = TestApp::spawn_with(|c| {
        c.start_workers = true;
        c.default_experiment = ExperimentConfig {
            feedback: FeedbackMode::Evaluative,
            evaluative: EvaluativeConfig {
                watch_seconds: 6.0,
                watch_fps: Some(7.5),
                ..EvaluativeConfig::default()
            },
            ..ExperimentConfig::default()
        };
    })
    .await;
    let Some(driver) = Driver::start().await else {
        return;
    };
    driver
        .goto(&format!("{}/watch?experiment=1", app.url))
        .await;
    // The clips the page plays, in order, and how often it was seen replaying one meanwhile.
    let mut played: Vec<i64> = Vec::new();
    let mut replaying = 0;
    let deadline = Instant::now() + Duration::from_secs(50);
    while played.len() < 4 && Instant::now() < deadline {
        let (state, clip, _) = watch_probe(&driver).await;
        let note = driver
            .eval("return document.getElementById('note').hidden;")
            .await;
        if let (Ok(clip), "playing") = (clip.parse::<i64>(), state.as_str()) {
            if played.last() != Some(&clip) {
                played.push(clip);
            }
            replaying += usize::from(note == Value::Bool(false));
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert_eq!(played.len(), 4, "played {played:?} in 50 s");
    // Each clip is the one the worker made right after the one before: a trainer at a
    // person's pace sees the watched episode go on without a stretch left out.
    assert!(
        played.windows(2).all(|w| w[1] == w[0] + 1),
        "clips played: {played:?}"
    );
    // Whether the worker made each clip before the one on screen ended is this machine's
    // speed (Chromium competes with it for the CPU), not the page's behaviour: a wait is
    // allowed, and replaying meanwhile did not break the order above.
    if replaying > 0 {
        eprintln!("the page replayed a clip while it waited ({replaying} samples of 100 ms)");
    }
}

#[tokio::test]
async fn the_watch_page_plays_segments_and_the_next_clip_back_to_back_then_replays_while_waiting() {
    use clicker::config::FeedbackMode;
    let app = TestApp::spawn().await;
    let experiment = app.experiment_with("watch", FeedbackMode::Evaluative).await;
    // Two clips of two 20-frame segments at 20 fps: 2 s each. The newer plays first.
    let (older, frames) = app.seed_watch_clip(experiment, 2, 20.0).await;
    let (newer, _) = app.seed_watch_clip(experiment, 2, 20.0).await;
    let Some(driver) = Driver::start().await else {
        return;
    };
    driver
        .goto(&format!("{}/watch?experiment={experiment}", app.url))
        .await;
    // (clip, frame, share of opaque pixels) as the page shows them, sampled until the older clip replays.
    let mut seen: Vec<(String, i64, f64)> = Vec::new();
    let mut pressed = false;
    let deadline = Instant::now() + Duration::from_secs(15);
    let replayed = loop {
        let probe = driver
            .eval(
                "const c = document.getElementById('watch-canvas');\
                 const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;\
                 let drawn = 0; for (let i = 0; i < d.length; i += 16) { if (d[i+3] === 255) drawn++; }\
                 return [c.dataset.clip || '', c.dataset.frame || '', drawn / (d.length / 16)];",
            )
            .await;
        let clip = probe[0].as_str().unwrap_or("").to_string();
        if let Ok(frame) = probe[1].as_str().unwrap_or("").parse::<i64>() {
            let drawn = probe[2].as_f64().unwrap_or(0.0);
            let replay = seen
                .last()
                .is_some_and(|(c, f, _)| *c == older.to_string() && clip == *c && frame < *f);
            // A press as the older clip takes over: it says the newer one played before it.
            if clip == older.to_string() && !pressed {
                driver.press("g").await;
                pressed = true;
            }
            seen.push((clip, frame, drawn));
            if replay {
                break true;
            }
        }
        if Instant::now() >= deadline {
            break false;
        }
        tokio::time::sleep(Duration::from_millis(25)).await;
    };
    let clips: Vec<&str> = seen.iter().map(|(c, _, _)| c.as_str()).collect();
    assert!(replayed, "the older clip never replayed: {seen:?}");
    let newer_id = newer.to_string();
    let older_id = older.to_string();
    let switch = clips
        .iter()
        .position(|c| *c == older_id)
        .expect("the older clip played");
    assert!(
        clips[..switch].iter().all(|c| *c == newer_id),
        "the newest clip comes first: {clips:?}"
    );
    // The newer clip ran into its second segment, and the older one took over from its
    // first frames: no wait between them (the sampling is every 25 ms + a round trip).
    assert!(seen[..switch].iter().any(|(_, f, _)| *f >= 20), "{seen:?}");
    assert!(
        seen[switch - 1].1 >= frames - 8 && seen[switch].1 <= 8,
        "a gap between the clips: {:?} then {:?}",
        seen[switch - 1],
        seen[switch]
    );
    // Every sampled frame showed a whole drawing, never an empty (transparent) canvas.
    assert!(seen.iter().all(|(_, _, drawn)| *drawn > 0.99), "{seen:?}");
    let note = driver
        .eval("return document.getElementById('note').hidden;")
        .await;
    assert_eq!(note, false, "the page says it is replaying while it waits");
    // A press in the replay says the clip played before is the clip itself.
    driver.press("b").await;
    let rows = stored_presses(&app, experiment, 2).await;
    let after: Vec<_> = rows.iter().map(|r| (r.clip_id, r.after_clip)).collect();
    assert_eq!(after, [(older, Some(newer)), (older, Some(older))]);
}

#[tokio::test]
async fn once_the_experiment_is_finished_the_watch_page_says_so_as_it_replays() {
    // One clip of three 20-frame segments at 20 fps: 3 s, then it replays.
    let Some(Watching {
        app,
        experiment,
        driver,
        ..
    }) = Watching::start(20.0).await
    else {
        return;
    };
    // The page asks for the next clip within a second or two: the answer says why none comes.
    finish_and_see_why(
        &app,
        &driver,
        experiment,
        "note",
        "is finished: it takes no more presses",
    )
    .await;
    let error = driver
        .eval("return document.getElementById('error').hidden;")
        .await;
    assert_eq!(
        error, true,
        "a finished experiment is no error of the trainer's"
    );
}

#[tokio::test]
async fn on_a_slow_connection_the_watch_page_reports_progress_once_a_second_not_once_a_round_trip()
{
    // Three segments of 20 frames at 10 fps: 6 s of play, a new frame every 100 ms, well
    // within one round trip.
    // (`app` held to the end: the server must outlive the page.)
    let Some(Watching {
        app: _app, driver, ..
    }) = Watching::start(10.0).await
    else {
        return;
    };
    driver.throttle(250).await;
    let posts = "return performance.getEntriesByType('resource')\
                 .filter((e) => e.name.includes('/presses')).length;";
    let before = driver.eval(posts).await.as_i64().unwrap();
    tokio::time::sleep(Duration::from_secs(4)).await;
    let sent = driver.eval(posts).await.as_i64().unwrap() - before;
    // One a second, and one as the clip ends; no presses to send at once.
    assert!(
        (2..=6).contains(&sent),
        "{sent} progress reports in 4 s on a 250 ms round trip"
    );
}

#[tokio::test]
async fn a_trainer_paused_while_watching_is_told_why_and_the_page_stops_taking_presses() {
    // Three segments of 20 frames at 2 fps: 30 s of play, longer than the test.
    let Some(Watching {
        app,
        experiment,
        driver,
        ..
    }) = Watching::start(2.0).await
    else {
        return;
    };
    let trainers: Value = app
        .get_json("/api/v1/trainers", Some(common::ADMIN_TOKEN))
        .await;
    let id = trainers["trainers"][0]["id"]
        .as_i64()
        .expect("the page's trainer");
    let paused = app
        .post_json(
            &format!("/api/v1/trainers/{id}/pause"),
            Some(common::ADMIN_TOKEN),
            &json!({"reason": "test"}),
        )
        .await;
    assert_eq!(paused.status(), reqwest::StatusCode::OK);
    // The next report (within a second) is refused: the page stops and says why.
    driver
        .wait_for("return document.body.dataset.state;", |s| s == "stopped")
        .await;
    shows(&driver, "error", "paused").await;
    let off = driver
        .eval(
            "return [...document.querySelectorAll('[data-word], [data-control]')].every((b) => b.disabled)\
             && document.getElementById('note').hidden;",
        )
        .await;
    assert_eq!(off, true, "buttons disabled, no replay note");
    let (_, _, held) = watch_probe(&driver).await;
    driver.press("g").await;
    tokio::time::sleep(Duration::from_millis(1200)).await;
    let (_, _, later) = watch_probe(&driver).await;
    assert_eq!(later, held, "the clip no longer plays");
    let toast = driver
        .eval("return document.getElementById('toast').textContent;")
        .await;
    assert_eq!(toast, "", "no press acknowledged that would be thrown away");
    assert!(driver.eval(WATCH_QUEUE).await.is_null());
    assert!(app
        .store()
        .presses_after(experiment, 0, 10)
        .await
        .unwrap()
        .is_empty());
}

#[tokio::test]
async fn presses_given_while_the_network_is_down_are_kept_and_sent_once_it_is_back() {
    // Three segments of 20 frames at 2 fps: 30 s of play, longer than the test.
    let Some(Watching {
        app,
        experiment,
        clip,
        driver,
        ..
    }) = Watching::start(2.0).await
    else {
        return;
    };
    driver.set_offline(true).await;
    let mut frames = Vec::new();
    for key in ["g", "b", "g"] {
        let (_, _, before) = watch_probe(&driver).await;
        driver.press(key).await;
        let (_, _, after) = watch_probe(&driver).await;
        frames.push((before.unwrap(), after.unwrap()));
        tokio::time::sleep(Duration::from_millis(300)).await;
    }
    let sync = driver.eval(SYNC).await;
    assert_eq!(sync, "0 saved · 3 pending", "the page says what waits");
    let toast = driver
        .eval("return document.getElementById('toast').textContent;")
        .await;
    assert_eq!(toast, "+1 Good", "presses are acknowledged offline too");
    tokio::time::sleep(OFFLINE).await;
    assert!(app
        .store()
        .presses_after(experiment, 0, 10)
        .await
        .unwrap()
        .is_empty());

    driver.set_offline(false).await;
    let back = Instant::now();
    let rows = loop {
        let rows = app.store().presses_after(experiment, 0, 10).await.unwrap();
        if rows.len() >= 3 {
            break rows;
        }
        assert!(
            back.elapsed() < BACK_ONLINE,
            "{} of 3 presses saved within {BACK_ONLINE:?} of the network coming back",
            rows.len()
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    let words: Vec<&str> = rows.iter().map(|r| r.word.as_str()).collect();
    assert_eq!(words, ["good", "bad", "good"]);
    for (row, (before, after)) in rows.iter().zip(&frames) {
        assert_eq!(row.clip_id, clip);
        assert!(
            (before - 1..=after + 1).contains(&row.frame),
            "stored frame {} outside [{before} − 1, {after} + 1]: the frame of the key event, not of the send",
            row.frame
        );
    }
    driver.wait_for(SYNC, |sync| sync == "3 saved").await;

    // Closed while offline: the press waits in localStorage. Whichever gets it through — the
    // page's last send as it closes (Chromium may let it out once the emulation lifts) or
    // the next visit, which sends it again — it is stored once.
    driver.set_offline(true).await;
    driver.press("b").await;
    let kept = driver.eval(WATCH_QUEUE).await;
    assert!(
        kept.as_str().is_some_and(|q| q.contains("\"bad\"")),
        "the press waits in localStorage: {kept}"
    );
    driver.goto("about:blank").await;
    driver.set_offline(false).await;
    driver
        .goto(&format!("{}/watch?experiment={experiment}", app.url))
        .await;
    driver.wait_for(WATCH_QUEUE, Value::is_null).await;
    let rows = app.store().presses_after(experiment, 0, 10).await.unwrap();
    let words: Vec<&str> = rows.iter().map(|r| r.word.as_str()).collect();
    assert_eq!(words, ["good", "bad", "good", "bad"], "stored once each");
}

/// How a page lays out: its scroll width, the screen's size, and each `selector`'s box
/// (left, top, right, bottom, height) in CSS pixels. The screen, not the window: a phone's
/// browser zooms out to show a page wider than itself, and the window then grows with it.
async fn layout(driver: &Driver, selectors: &[&str]) -> Value {
    let script = format!(
        "const boxes = {selectors:?}.map((s) => {{ const r = document.querySelector(s).getBoundingClientRect();\
           return [r.left, r.top, r.right, r.bottom, r.height]; }});\
         return [document.documentElement.scrollWidth, screen.width, screen.height, boxes];"
    );
    driver.eval(&script).await
}

/// Asserts the page needs no sideways scrolling and shows every `(selector, min height)`
/// whole on the screen, at least that tall: a trainer on a phone answers without scrolling.
async fn assert_fits_the_phone(driver: &Driver, page: &str, elements: &[(&str, f64)]) {
    let selectors: Vec<&str> = elements.iter().map(|(s, _)| *s).collect();
    let seen = layout(driver, &selectors).await;
    let number = |v: &Value| v.as_f64().unwrap_or(f64::NAN);
    let (scroll_width, width, height) = (number(&seen[0]), number(&seen[1]), number(&seen[2]));
    assert!(
        scroll_width <= width,
        "{page} scrolls sideways: {scroll_width} px wide on a {width} px screen"
    );
    for ((selector, min_height), b) in elements
        .iter()
        .zip(seen[3].as_array().into_iter().flatten())
    {
        let [left, top, right, bottom, tall] = [0, 1, 2, 3, 4].map(|i| number(&b[i]));
        assert!(
            left >= 0.0 && top >= 0.0 && right <= width && bottom <= height,
            "{page}: {selector} at ({left}, {top})–({right}, {bottom}) is not on the {width} × {height} screen"
        );
        assert!(
            tall >= *min_height,
            "{page}: {selector} is {tall} px tall, under {min_height} px for a finger"
        );
    }
}

#[tokio::test]
async fn on_the_smallest_phone_both_clips_and_every_answer_are_on_one_screen() {
    let app = TestApp::spawn().await;
    app.seed_rendered_pair(0.0).await;
    let Some(driver) = Driver::start_small_phone().await else {
        return;
    };
    driver.goto(&format!("{}/label", app.url)).await;
    driver.wait_ready(None).await;
    let mut elements = vec![("#clip-left", 90.0), ("#clip-right", 90.0)];
    elements.extend(
        [
            ".choice-left",
            ".choice-right",
            ".choice-equal",
            ".choice-unsure",
        ]
        .map(|c| (c, 44.0)),
    );
    assert_fits_the_phone(&driver, "/label on 320 × 568", &elements).await;
}

#[tokio::test]
async fn on_a_phone_both_pages_fit_the_screen_and_a_tap_labels_or_presses() {
    use clicker::config::FeedbackMode;
    let app = TestApp::spawn().await;
    app.seed_rendered_pair(0.0).await;
    let experiment = app.experiment_with("watch", FeedbackMode::Evaluative).await;
    let (clip, frames) = app.seed_watch_clip(experiment, 3, 2.0).await;
    let Some(driver) = Driver::start_phone().await else {
        return;
    };

    driver.goto(&format!("{}/label", app.url)).await;
    let shown = driver.wait_ready(None).await;
    let choices = [
        ".choice-left",
        ".choice-right",
        ".choice-equal",
        ".choice-unsure",
    ];
    let mut elements = vec![("#clip-left", 100.0), ("#clip-right", 100.0)];
    elements.extend(choices.map(|c| (c, 44.0)));
    assert_fits_the_phone(&driver, "/label", &elements).await;
    driver.tap(".choice-left").await;
    let pairs = clicker::domain::ExperimentId(1);
    stored_labels(&app, pairs, 1, LABEL_WAIT, "the tap's label").await;
    let labels = app.store().labels_after(pairs, 0, 10).await.unwrap();
    assert_eq!(
        (labels[0].task_id.0.to_string(), labels[0].choice.as_str()),
        (shown, "left")
    );

    play_watch(&driver, &app, experiment, clip).await;
    assert_fits_the_phone(
        &driver,
        "/watch",
        &[
            ("#watch-canvas", 200.0),
            (".word-positive", 44.0),
            (".word-negative", 44.0),
            ("#pause", 44.0),
        ],
    )
    .await;
    let (_, _, before) = watch_probe(&driver).await;
    driver.tap(".word-negative").await;
    let (_, _, after) = watch_probe(&driver).await;
    let (before, after) = (before.unwrap(), after.unwrap());
    let rows = stored_presses(&app, experiment, 1).await;
    assert_eq!((rows[0].clip_id, rows[0].word.as_str()), (clip, "bad"));
    assert!(
        (before - 1..=after + 1).contains(&rows[0].frame) && rows[0].frame < frames,
        "stored frame {} outside [{before} − 1, {after} + 1]",
        rows[0].frame
    );
    let toast = driver
        .eval("return document.getElementById('toast').textContent;")
        .await;
    assert_eq!(toast, "−1 Bad", "the tap is acknowledged at once");
    // A scroll that starts on a button is no press; a tap after it is.
    driver.swipe(".word-positive", 60).await;
    driver.tap(".word-negative").await;
    let rows = stored_presses(&app, experiment, 2).await;
    let words: Vec<&str> = rows.iter().map(|r| r.word.as_str()).collect();
    assert_eq!(words, ["bad", "bad"], "the swipe stored a press");
}

#[tokio::test]
async fn on_a_phone_in_landscape_the_clips_are_not_shrunk_to_thumbnails() {
    use clicker::config::FeedbackMode;
    let app = TestApp::spawn().await;
    app.seed_rendered_pair(0.0).await;
    let experiment = app.experiment_with("watch", FeedbackMode::Evaluative).await;
    let (clip, _) = app.seed_watch_clip(experiment, 3, 2.0).await;
    let Some(driver) = Driver::start_phone_landscape().await else {
        return;
    };
    let width = |selector: &str| {
        format!("return document.querySelector('{selector}').getBoundingClientRect().width;")
    };
    driver.goto(&format!("{}/label", app.url)).await;
    driver.wait_ready(None).await;
    for clip in ["#clip-left", "#clip-right"] {
        let wide = driver.eval(&width(clip)).await.as_f64().unwrap();
        assert!(
            wide >= 180.0,
            "{clip} is {wide} px wide on an 844 × 390 screen"
        );
    }
    play_watch(&driver, &app, experiment, clip).await;
    let wide = driver.eval(&width("#watch-canvas")).await.as_f64().unwrap();
    assert!(
        wide >= 240.0,
        "the watch canvas is {wide} px wide on an 844 × 390 screen"
    );
}

#[tokio::test]
async fn the_experiment_page_shows_new_labels_without_a_reload_and_keeps_what_is_being_typed() {
    let app = TestApp::spawn().await;
    let Some(driver) = Driver::start().await else {
        return;
    };
    driver.open_experiment_page(&app).await;
    let labels = LABELS_SHOWN;
    driver.wait_for(labels, |v| v == "0").await;
    // The researcher starts typing a new quota, and the page is never reloaded meanwhile.
    driver
        .eval(
            "window.notReloaded = true;\
             document.querySelector('form[action$=\"/settings#settings\"] input[name=quota]').value = '40';",
        )
        .await;

    let trainer = app.new_trainer("Ada").await;
    let task = app.seed_pair(1.0, 5.0).await;
    assert_eq!(
        app.get("/api/v1/tasks/next", Some(&trainer)).await.status(),
        reqwest::StatusCode::OK
    );
    let labelled = app
        .post_json(
            &format!("/api/v1/tasks/{}/label", task.0),
            Some(&trainer),
            &json!({"choice": "right", "response_ms": 900}),
        )
        .await;
    assert_eq!(labelled.status(), reqwest::StatusCode::CREATED);

    let deadline = Instant::now() + Duration::from_secs(20);
    while driver.eval(labels).await != "1" {
        assert!(
            Instant::now() < deadline,
            "the page still shows {} labels",
            driver.eval(labels).await
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    let kept = driver
        .eval(
            "return [window.notReloaded === true,\
             document.querySelector('form[action$=\"/settings#settings\"] input[name=quota]').value,\
             document.body.innerText.includes('Ada')];",
        )
        .await;
    assert_eq!(
        kept,
        json!([true, "40", true]),
        "not reloaded, typing kept, trainer listed"
    );
}

/// How long the dashboard may take to show what changed: it refreshes every 5 s, or after 20
/// times as long as its last fetch took when that was slower (static/admin.js), so this
/// leaves a loaded machine a second a fetch.
const DASHBOARD_REFRESH: Duration = Duration::from_secs(30);

/// The start times of the dashboard's refreshes so far (its fetches of the live part), on
/// the page's clock.
const REFRESHES: &str =
    "const url = new URL(document.getElementById('live').dataset.live, location.href).href;\
                         return performance.getEntriesByType('resource')\
                         .filter(e => e.name === url).map(e => e.startTime);";

#[tokio::test]
async fn the_dashboard_asks_before_revoking_and_its_refresh_leaves_a_focused_button_alone() {
    let app = TestApp::spawn().await;
    let Some(driver) = Driver::start().await else {
        return;
    };
    let trainer = app.new_trainer("Grace").await;
    let task = app.seed_pair(1.0, 5.0).await;
    assert_eq!(
        app.get("/api/v1/tasks/next", Some(&trainer)).await.status(),
        reqwest::StatusCode::OK
    );
    let invite: Value = app
        .post_json(
            "/api/v1/experiments/1/invites",
            Some(common::ADMIN_TOKEN),
            &json!({}),
        )
        .await
        .json()
        .await
        .unwrap();
    let invite_url = invite["url"].as_str().unwrap().to_string();
    driver.open_experiment_page(&app).await;

    // A first label lists the trainer, with a Pause button in the refreshing part.
    let labelled = app
        .post_json(
            &format!("/api/v1/tasks/{}/label", task.0),
            Some(&trainer),
            &json!({"choice": "right"}),
        )
        .await;
    assert_eq!(labelled.status(), reqwest::StatusCode::CREATED);
    let pause = "return [...document.querySelectorAll('#live button')]\
                 .some(b => (b.getAttribute('aria-label') || '').startsWith('Pause trainer Grace'));";
    driver
        .wait_for_within(pause, DASHBOARD_REFRESH, |v| v == true)
        .await;
    // Focus on it, then another label arrives: the button keeps the focus (the part is
    // not swapped under it).
    let focused = driver
        .eval(
            "const b = [...document.querySelectorAll('#live button')]\
             .find(b => (b.getAttribute('aria-label') || '').startsWith('Pause trainer Grace'));\
             b.focus(); window.focused = b; return document.activeElement === b;",
        )
        .await;
    assert_eq!(focused, json!(true));
    let second = app.seed_pair(2.0, 6.0).await;
    assert_eq!(
        app.get("/api/v1/tasks/next", Some(&trainer)).await.status(),
        reqwest::StatusCode::OK
    );
    let labelled = app
        .post_json(
            &format!("/api/v1/tasks/{}/label", second.0),
            Some(&trainer),
            &json!({"choice": "left"}),
        )
        .await;
    assert_eq!(labelled.status(), reqwest::StatusCode::CREATED);
    // Two refreshes that began after it: the first fetched the part with both labels, and
    // had put it in or left it by the time the second began (admin.js asks again only once
    // one is done).
    let stored_at = driver.eval("return performance.now();").await;
    let stored_at = stored_at.as_f64().expect("the page's clock");
    driver
        .wait_for_within(REFRESHES, DASHBOARD_REFRESH * 2, |v| {
            let started = v.as_array().into_iter().flatten();
            started.filter(|t| t.as_f64() > Some(stored_at)).count() >= 2
        })
        .await;
    let still = driver
        .eval("return document.activeElement === window.focused && document.body.contains(window.focused);")
        .await;
    assert_eq!(still, json!(true), "the focused button was swapped away");
    let labels = LABELS_SHOWN;
    assert_eq!(
        driver.eval(labels).await,
        "1",
        "the part was left as it was, not swapped"
    );
    // Once the focus leaves, the part catches up.
    driver
        .eval("document.activeElement.blur(); return true;")
        .await;
    driver
        .wait_for_within(labels, DASHBOARD_REFRESH, |v| v == "2")
        .await;

    // Revoking asks first: declined, the invite still admits; accepted, it does not.
    let revoke = "const b = [...document.querySelectorAll('button.danger')]\
                  .find(b => (b.getAttribute('aria-label') || '').startsWith('Revoke invite'));\
                  b.form.requestSubmit(b); return true;";
    driver
        .eval(&format!(
            "window.confirm = () => false; {}",
            revoke.trim_end_matches(" return true;")
        ))
        .await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    let join = app.get_page(&invite_url.replace(&app.url, ""), None).await;
    assert_eq!(
        join.status(),
        reqwest::StatusCode::SEE_OTHER,
        "declined: still admits"
    );
    driver
        .eval(&format!("window.confirm = () => true; {revoke}"))
        .await;
    let join = invite_url.replace(&app.url, "");
    common::eventually("accepted: revoked", Duration::from_secs(10), || async {
        let status = app.get_page(&join, None).await.status();
        (status == reqwest::StatusCode::GONE).then_some(())
    })
    .await;
}
