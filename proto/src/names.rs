//! The rules for names that arrive over the network, one function per rule.
//!
//! A hash, a task, a slot, an actor id or a stage file's path in a message is untrusted: a
//! peer chose it. Each is checked here before it becomes part of a file name, a key
//! expression or a path, so that no message can name a file outside the place its role may
//! write, or a key outside its own.

/// The longest name a task, slot, actor or run may have (LIBERO's task names run to ~90).
pub const MAX_NAME: usize = 128;

/// Checks that `s` is a SHA-256 as crl writes one: 64 lower-case hexadecimal digits.
pub fn sha256(what: &str, s: &str) -> Result<(), String> {
    if s.len() == 64 && s.bytes().all(|b| matches!(b, b'0'..=b'9' | b'a'..=b'f')) {
        Ok(())
    } else {
        Err(format!("{what} {:?} is not a SHA-256 (64 lower-case hexadecimal digits)", clip(s)))
    }
}

/// Checks that `s` is a safe name for a task, slot, actor or run: 1 to [`MAX_NAME`] letters,
/// digits, `-`, `_` or `.`, starting with a letter or a digit. Such a name is one chunk of a
/// key expression and one component of a path, and never `..` or a command-line flag.
pub fn name(what: &str, s: &str) -> Result<(), String> {
    if s.is_empty() {
        return Err(format!("{what} must not be empty"));
    }
    if s.len() > MAX_NAME {
        return Err(format!("{what} {:?} is {} bytes long; at most {MAX_NAME}", clip(s), s.len()));
    }
    if let Some(c) = s.chars().find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))) {
        return Err(format!("{what} {:?} contains {c:?}; use letters, digits, '-', '_' or '.'", clip(s)));
    }
    if !s.as_bytes()[0].is_ascii_alphanumeric() {
        return Err(format!("{what} {:?} must start with a letter or a digit", clip(s)));
    }
    Ok(())
}

/// The files a stage's adapter directory may hold: PEFT's adapter (or a full fine-tune's
/// weights) and the model card PEFT writes beside it.
const ADAPTER_FILES: [&str; 5] =
    ["adapter_config.json", "adapter_model.safetensors", "README.md", "model.safetensors", "crl_full_finetune.json"];

/// The files of a learner's checkpoint besides its adapter (`trainer/adapter/`).
const TRAINER_FILES: [&str; 3] = ["optimizer.pt", "method.pt", "trainer.json"];

/// Checks that `path` is one of the files a learner's checkpoint of `stage` consists of:
/// `learner/stage-{stage}/state.json`, `…/trainer/{optimizer.pt, method.pt, trainer.json}`
/// or an adapter file under `…/trainer/adapter/` (directly, or in the subdirectory PEFT
/// gives a named adapter: DWE's per-task ones, named by a safe task name). A learner resumed
/// from that checkpoint is sent exactly these, and nothing else a message names is written.
pub fn checkpoint_file(stage: u32, path: &str) -> Result<(), String> {
    let prefix = format!("learner/stage-{stage}/");
    let rest = path.strip_prefix(&prefix);
    let ok = match rest {
        Some("state.json") => true,
        Some(r) => match r.strip_prefix("trainer/") {
            Some(f) if TRAINER_FILES.contains(&f) => true,
            Some(f) => f.strip_prefix("adapter/").is_some_and(|a| match a.split_once('/') {
                None => ADAPTER_FILES.contains(&a),
                Some((named, file)) => name("", named).is_ok() && ADAPTER_FILES.contains(&file),
            }),
            None => false,
        },
        None => false,
    };
    if ok {
        Ok(())
    } else {
        Err(format!(
            "refused stage file {:?}: stage {stage}'s checkpoint holds only {prefix}state.json, \
             {prefix}trainer/{{{}}} and {prefix}trainer/adapter/[NAME/]{{{}}}",
            clip(path),
            TRAINER_FILES.join(", "),
            ADAPTER_FILES.join(", ")
        ))
    }
}

/// Checks that `path` is a file the learner's end of `stage` may hand the coordinator: one of
/// `adapters/stage-{stage}/`'s adapter files, or a file of that stage's checkpoint
/// ([`checkpoint_file`]). Never the run's `config.toml`, a venv, or anything imported.
pub fn stage_file(stage: u32, path: &str) -> Result<(), String> {
    let adapter = format!("adapters/stage-{stage}/");
    match path.strip_prefix(&adapter) {
        Some(f) if ADAPTER_FILES.contains(&f) => Ok(()),
        Some(_) => {
            Err(format!("refused stage file {:?}: {adapter} holds only {}", clip(path), ADAPTER_FILES.join(", ")))
        }
        None => checkpoint_file(stage, path)
            .map_err(|e| format!("{e}; its adapter is {adapter}{{{}}}", ADAPTER_FILES.join(", "))),
    }
}

/// At most 80 characters of `s`, for an error message about a name that may be huge.
pub fn clip(s: &str) -> String {
    if s.chars().count() <= 80 {
        s.to_string()
    } else {
        format!("{}…", s.chars().take(80).collect::<String>())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn hashes_are_64_lower_case_hex_digits() {
        assert!(sha256("h", &"ab".repeat(32)).is_ok());
        for bad in
            ["/etc/passwd", "", &"AB".repeat(32), &"a".repeat(63), &"a".repeat(65), &format!("../{}", "a".repeat(61))]
        {
            let e = sha256("policy.base_sha256", bad).unwrap_err();
            assert!(e.contains("policy.base_sha256") && e.contains("64 lower-case"), "{e}");
        }
    }

    #[test]
    fn names_are_one_safe_component() {
        for good in ["place-green-plate", "a", "PickCube-v1", "libero_10.task_3", "hostname-123"] {
            assert!(name("task", good).is_ok(), "{good}");
        }
        for bad in ["", "..", ".", ".hidden", "-rf", "a/b", "a b", "a*", "$x", "a\0b", "é", &"a".repeat(129)] {
            assert!(name("task", bad).is_err(), "{bad:?}");
        }
        // MAX_NAME bytes pass, one more does not.
        assert!(name("task", &"a".repeat(MAX_NAME)).is_ok());
        let e = name("task", &"a".repeat(MAX_NAME + 1)).unwrap_err();
        assert!(e.contains("129 bytes long; at most 128"), "{e}");
    }

    #[test]
    fn an_error_quotes_at_most_80_characters_of_a_name() {
        assert_eq!(clip(&"é".repeat(80)), "é".repeat(80));
        assert_eq!(clip(&format!("{}xyz", "a".repeat(80))), format!("{}…", "a".repeat(80)));
        let e = name("task", &format!("{}/", "b".repeat(200))).unwrap_err();
        assert!(e.contains(&format!("\"{}…\"", "b".repeat(80))), "{e}");
    }

    #[test]
    fn a_stage_hands_over_its_adapter_and_checkpoint_and_nothing_else() {
        for good in [
            "adapters/stage-2/adapter_model.safetensors",
            "adapters/stage-2/adapter_config.json",
            "adapters/stage-2/README.md",
            "learner/stage-2/state.json",
            "learner/stage-2/trainer/optimizer.pt",
            "learner/stage-2/trainer/trainer.json",
            "learner/stage-2/trainer/adapter/adapter_model.safetensors",
            "learner/stage-2/trainer/adapter/reach-left/adapter_config.json",
        ] {
            assert_eq!(stage_file(2, good), Ok(()), "{good}");
        }
        for bad in [
            "config.toml",
            "state.json",
            ".venv/lib/python3.11/site-packages/x.pth",
            "adapters/stage-1/adapter_model.safetensors",
            "adapters/stage-2/x.pth",
            "adapters/stage-2/sub/adapter_config.json",
            "learner/stage-2/../../config.toml",
            "learner/stage-2/trainer/adapter/../../../../config.toml",
            "learner/stage-3/state.json",
            "learner/stage-2/trainer/evil.py",
            "learner/stage-2/trainer/adapter/../adapter_config.json",
            "learner/stage-2/trainer/adapter/a/b/adapter_config.json",
            "learner/stage-2/trainer/adapter/x/evil.pth",
            "/etc/passwd",
        ] {
            let e = stage_file(2, bad).unwrap_err();
            assert!(e.contains("refused stage file"), "{bad}: {e}");
        }
        assert!(
            checkpoint_file(2, "adapters/stage-2/adapter_model.safetensors").is_err(),
            "a checkpoint is the learner's files only"
        );
    }

    proptest! {
        /// Whatever a peer sends, a name that passes is one path component that stays where it
        /// is put, and a stage file that passes is a relative path without `..`.
        #[test]
        fn what_passes_cannot_leave_its_directory(s in "\\PC{0,140}", stage in 0u32..5) {
            if name("n", &s).is_ok() {
                let p = std::path::Path::new(&s);
                prop_assert!(p.components().count() == 1);
                prop_assert!(matches!(p.components().next(), Some(std::path::Component::Normal(_))));
                prop_assert!(!s.starts_with('-') && !s.contains(['/', '*', '$', '?', '#']));
            }
            if stage_file(stage, &s).is_ok() {
                let p = std::path::Path::new(&s);
                prop_assert!(p.components().all(|c| matches!(c, std::path::Component::Normal(_))));
            }
            if sha256("h", &s).is_ok() {
                prop_assert!(name("h", &s).is_ok(), "a hash is also a safe name");
            }
        }

        /// Names built from the allowed alphabet pass; one disallowed byte anywhere fails.
        #[test]
        fn one_bad_character_anywhere_is_refused(head in "[a-z0-9]", tail in "[A-Za-z0-9._-]{0,60}", bad in "[/ *$?#\\\\:\"'`;|&<>\\x00-\\x1f]", at in 0usize..62) {
            let good = format!("{head}{tail}");
            prop_assert!(name("n", &good).is_ok());
            let at = (at % good.len()).max(1);
            let broken = format!("{}{bad}{}", &good[..at], &good[at..]);
            prop_assert!(name("n", &broken).is_err(), "{broken:?}");
        }
    }
}
