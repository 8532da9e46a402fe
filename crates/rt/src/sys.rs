//! Errno formatting for the OS-facing modules, so failure reasons read like
//! "EPERM: operation not permitted" in start-up logs.

/// The calling thread's current errno (only meaningful right after a failed call).
pub(crate) fn last_errno() -> i32 {
    std::io::Error::last_os_error().raw_os_error().unwrap_or(0)
}

/// Symbolic name of the errnos the RT setup calls can realistically return.
fn errno_name(errno: i32) -> Option<&'static str> {
    Some(match errno {
        libc::EPERM => "EPERM",
        libc::ENOENT => "ENOENT",
        libc::ESRCH => "ESRCH",
        libc::EINTR => "EINTR",
        libc::EIO => "EIO",
        libc::ENXIO => "ENXIO",
        libc::EBADF => "EBADF",
        libc::EAGAIN => "EAGAIN",
        libc::ENOMEM => "ENOMEM",
        libc::EACCES => "EACCES",
        libc::EFAULT => "EFAULT",
        libc::EBUSY => "EBUSY",
        libc::ENODEV => "ENODEV",
        libc::EINVAL => "EINVAL",
        libc::EROFS => "EROFS",
        libc::ENOSYS => "ENOSYS",
        libc::ENOTSUP => "ENOTSUP",
        _ => return None,
    })
}

/// "NAME: text" for an errno, e.g. `EPERM: operation not permitted`.
pub(crate) fn describe_errno(errno: i32) -> String {
    // std's Display appends " (os error N)"; strip it and lower-case the first
    // letter so the text composes into "call: EPERM: operation not permitted".
    let full = std::io::Error::from_raw_os_error(errno).to_string();
    let text = match full.rfind(" (os error") {
        Some(cut) => &full[..cut],
        None => full.as_str(),
    };
    let mut chars = text.chars();
    let text: String = match chars.next() {
        Some(first) => first.to_lowercase().chain(chars).collect(),
        None => String::new(),
    };
    match errno_name(errno) {
        Some(name) => format!("{name}: {text}"),
        None => format!("errno {errno}: {text}"),
    }
}

/// Describe an `io::Error`, using the errno form when it carries one.
pub(crate) fn describe_io(err: &std::io::Error) -> String {
    match err.raw_os_error() {
        Some(errno) => describe_errno(errno),
        None => err.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eperm_reads_like_the_man_page() {
        assert_eq!(
            describe_errno(libc::EPERM),
            "EPERM: operation not permitted"
        );
    }

    #[test]
    fn unknown_errno_still_formats() {
        assert!(describe_errno(4000).starts_with("errno 4000: "));
    }
}
