//! A property-test harness for the scenario loader and the CSV reader: random mutations of
//! the seed corpus (tests/fuzz/corpus) must give Ok or a clean error, never a panic.
//! CI runs a few thousand cases; `MUX_FUZZ_CASES=200000 cargo test --release --test tests fuzz`
//! runs longer (the README gives the duration and result of such a run).
use crate::util::*;
use std::path::Path;

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        self.0 >> 17
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

const TOKENS: &[&str] = &[
    "0",
    "-1",
    "1e308",
    "nan",
    "inf",
    "-inf",
    "\"x\"",
    "[",
    "]",
    "{",
    "}",
    "=",
    ",",
    "\n",
    "[[plant]]",
    "1e-320",
    "99999999999999999999",
    "",
    "angle_deg",
    "pi",
    "\u{0}",
    "é",
    "steps = 0",
];

fn mutate(rng: &mut Rng, s: &str) -> String {
    let mut b: Vec<char> = s.chars().collect();
    for _ in 0..1 + rng.below(4) {
        if b.is_empty() {
            break;
        }
        let i = rng.below(b.len());
        match rng.below(5) {
            0 => {
                b.remove(i);
            }
            1 => {
                let tok = TOKENS[rng.below(TOKENS.len())];
                for (k, c) in tok.chars().enumerate() {
                    b.insert((i + k).min(b.len()), c);
                }
            }
            2 => {
                // delete a line
                let start = b[..i].iter().rposition(|c| *c == '\n').map(|p| p + 1).unwrap_or(0);
                let end = b[i..]
                    .iter()
                    .position(|c| *c == '\n')
                    .map(|p| i + p + 1)
                    .unwrap_or(b.len());
                b.drain(start..end);
            }
            3 => {
                let j = rng.below(b.len());
                b.swap(i, j);
            }
            _ => {
                // replace a number-ish run with a token
                let tok = TOKENS[rng.below(TOKENS.len())];
                let end = (i..b.len())
                    .find(|&k| !(b[k].is_ascii_digit() || b[k] == '.'))
                    .unwrap_or(b.len());
                b.splice(i..end, tok.chars());
            }
        }
    }
    b.into_iter().collect()
}

fn cases() -> usize {
    std::env::var("MUX_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(3000)
}

#[test]
fn fuzz_scenario_loader_never_panics() {
    let dir = root().join("tests/fuzz/corpus");
    let seeds: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.path().extension().is_some_and(|x| x == "toml"))
        .map(|e| std::fs::read_to_string(e.path()).unwrap())
        .collect();
    assert!(seeds.len() >= 4);
    let mut rng = Rng(0x5eed);
    let t0 = std::time::Instant::now();
    let (mut ok, mut bad) = (0, 0);
    for _ in 0..cases() {
        let k = rng.below(seeds.len());
        let s = mutate(&mut rng, &seeds[k]);
        let r = std::panic::catch_unwind(|| mux_ocp::scenario::parse(&s, Path::new("fuzz.toml")).map(|_| ()));
        match r {
            Ok(Ok(())) => ok += 1,
            Ok(Err(e)) => {
                assert!(
                    e.0.starts_with("fuzz.toml: "),
                    "message does not name the file: {}",
                    e.0
                );
                bad += 1
            }
            Err(_) => panic!("scenario loader panicked on:\n{s}"),
        }
    }
    eprintln!(
        "fuzz scenario: {} cases in {:.1} s: {ok} accepted, {bad} rejected, 0 panics",
        cases(),
        t0.elapsed().as_secs_f64()
    );
}

#[test]
fn fuzz_csv_reader_never_panics() {
    let ens = mux_ocp::scenario::load(&scenario("quick_satellites.toml")).unwrap();
    let seed = std::fs::read_to_string(root().join("tests/fuzz/corpus/quick_satellites.csv")).unwrap();
    let t = Tmp::new("fuzzcsv");
    let p = t.path("f.csv");
    let mut rng = Rng(0xc5f);
    let t0 = std::time::Instant::now();
    let n = cases() / 3;
    for _ in 0..n {
        let s = mutate(&mut rng, &seed);
        std::fs::write(&p, &s).unwrap();
        let r = std::panic::catch_unwind(|| mux_ocp::output::csvio::read(&p, &ens).map(|_| ()));
        match r {
            Ok(Ok(())) => {}
            Ok(Err(e)) => assert!(e.0.contains("f.csv"), "{}", e.0),
            Err(_) => panic!("CSV reader panicked on:\n{s}"),
        }
    }
    eprintln!("fuzz csv: {n} cases in {:.1} s, 0 panics", t0.elapsed().as_secs_f64());
}
