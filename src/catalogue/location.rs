//! Where a catalogue lives: a SQLite file, or a PostgreSQL database named by a URL.
//!
//! Told apart once, where the user names it (`--catalogue`, `DRIVEMETA_CATALOGUE`,
//! `catalogue copy`'s arguments), so nothing after that asks a path whether it is a URL.
//! Shown (`Display`, `Debug`, messages, `status`, the report) with the URL's password removed.

use std::ffi::OsString;
use std::fmt;
use std::path::{Path, PathBuf};

/// A catalogue's place.
#[derive(Clone, PartialEq, Eq)]
pub enum Location {
    /// A SQLite file (created by `ingest` where missing).
    Sqlite(PathBuf),
    /// A PostgreSQL database that many workers share.
    Postgres(PostgresUrl),
}

/// A `postgres://` or `postgresql://` URL, password included: only [`PostgresUrl::connect_to`]
/// hands it out whole.
#[derive(Clone, PartialEq, Eq)]
pub struct PostgresUrl(String);

impl PostgresUrl {
    /// The URL to connect with (password included): never for messages. A URL with a user
    /// and no host (`postgres://me@/cat?host=/run/postgresql`, as libpq takes for a Unix
    /// socket) comes with the user and password as parameters instead, which sqlx reads
    /// (its URL parser refuses an empty host after a user).
    pub fn connect_to(&self) -> std::borrow::Cow<'_, str> {
        let Some(scheme_end) = self.0.find("://") else { return self.0.as_str().into() };
        let rest = &self.0[scheme_end + 3..];
        let authority_end = rest.find(['/', '?']).unwrap_or(rest.len());
        let Some(at) = rest[..authority_end].rfind('@') else { return self.0.as_str().into() };
        if at + 1 != authority_end {
            return self.0.as_str().into();
        }
        let (user, password) = match rest[..at].split_once(':') {
            Some((user, password)) => (user, Some(password)),
            None => (&rest[..at], None),
        };
        let after = &rest[authority_end..];
        let (path, query) = after.split_once('?').unwrap_or((after, ""));
        let mut parameters: Vec<String> = query.split('&').filter(|p| !p.is_empty()).map(str::to_string).collect();
        // Already percent-encoded in the user information: the same encoding in a query.
        parameters.push(format!("user={user}"));
        if let Some(password) = password {
            parameters.push(format!("password={password}"));
        }
        format!("{}://{path}?{}", &self.0[..scheme_end], parameters.join("&")).into()
    }

    /// The URL without its password, for messages and `status`.
    pub fn redacted(&self) -> String {
        redacted(&self.0)
    }
}

/// Whether `text` names a PostgreSQL database rather than a SQLite file.
fn is_postgres_url(text: &str) -> bool {
    text.starts_with("postgres://") || text.starts_with("postgresql://")
}

/// `url` without its password (`postgres://me:***@db/cat`); any other text as it is.
fn redacted(url: &str) -> String {
    match (url.find("://"), url.rfind('@')) {
        (Some(scheme), Some(at)) if at > scheme => {
            let credentials = &url[scheme + 3..at];
            match credentials.find(':') {
                Some(colon) => format!("{}{}:***{}", &url[..scheme + 3], &credentials[..colon], &url[at..]),
                None => url.to_string(),
            }
        }
        _ => url.to_string(),
    }
}

impl Location {
    /// The SQLite file, or `None` for a PostgreSQL database.
    pub fn sqlite_file(&self) -> Option<&Path> {
        match self {
            Location::Sqlite(path) => Some(path),
            Location::Postgres(_) => None,
        }
    }

    pub fn is_postgres(&self) -> bool {
        matches!(self, Location::Postgres(_))
    }
}

impl From<PathBuf> for Location {
    fn from(path: PathBuf) -> Location {
        match path.to_str() {
            Some(text) if is_postgres_url(text) => Location::Postgres(PostgresUrl(text.to_string())),
            _ => Location::Sqlite(path),
        }
    }
}

impl From<&Path> for Location {
    fn from(path: &Path) -> Location {
        Location::from(path.to_path_buf())
    }
}

impl From<&PathBuf> for Location {
    fn from(path: &PathBuf) -> Location {
        Location::from(path.clone())
    }
}

impl From<&str> for Location {
    fn from(text: &str) -> Location {
        Location::from(PathBuf::from(text))
    }
}

impl From<String> for Location {
    fn from(text: String) -> Location {
        Location::from(PathBuf::from(text))
    }
}

impl From<OsString> for Location {
    fn from(text: OsString) -> Location {
        Location::from(PathBuf::from(text))
    }
}

impl From<&Location> for Location {
    fn from(location: &Location) -> Location {
        location.clone()
    }
}

impl std::str::FromStr for Location {
    type Err = std::convert::Infallible;

    fn from_str(text: &str) -> Result<Location, Self::Err> {
        Ok(Location::from(text))
    }
}

impl fmt::Display for Location {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Location::Sqlite(path) => write!(f, "{}", path.display()),
            Location::Postgres(url) => f.write_str(&url.redacted()),
        }
    }
}

/// As `Display`: a `{:?}` in a log line must not show a password either.
impl fmt::Debug for Location {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Location::Sqlite(path) => f.debug_tuple("Sqlite").field(path).finish(),
            Location::Postgres(url) => f.debug_tuple("Postgres").field(&url.redacted()).finish(),
        }
    }
}

impl fmt::Debug for PostgresUrl {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_tuple("PostgresUrl").field(&self.redacted()).finish()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_url_is_postgres_and_anything_else_a_sqlite_file() {
        for url in ["postgres://u@h/db", "postgresql://h/db"] {
            assert!(Location::from(url).is_postgres(), "{url}");
        }
        for file in ["drivemeta.sqlite", "/data/postgres.sqlite", "postgres:/x", "./postgres://x"] {
            assert_eq!(Location::from(file).sqlite_file(), Some(Path::new(file)), "{file}");
        }
    }

    #[test]
    fn a_password_is_kept_to_connect_and_shown_nowhere() {
        let location = Location::from("postgres://me:secret@db:5432/cat");
        let Location::Postgres(url) = &location else { panic!("{location}") };
        assert_eq!(url.connect_to(), "postgres://me:secret@db:5432/cat");
        // A user without a host (a Unix socket named by `host`): user and password as parameters.
        let socket = match Location::from(PathBuf::from("postgres://me:s%40cret@/cat?host=/run/postgresql")) {
            Location::Postgres(url) => url,
            other => panic!("{other:?}"),
        };
        assert_eq!(socket.connect_to(), "postgres:///cat?host=/run/postgresql&user=me&password=s%40cret");
        assert_eq!(socket.redacted(), "postgres://me:***@/cat?host=/run/postgresql");
        assert_eq!(location.to_string(), "postgres://me:***@db:5432/cat");
        for shown in [format!("{location:?}"), format!("{url:?}")] {
            assert!(!shown.contains("secret") && shown.contains("me:***@db:5432/cat"), "{shown}");
        }
        assert_eq!(redacted("postgres://me@db/cat"), "postgres://me@db/cat");
        assert_eq!(redacted("postgresql://db/cat"), "postgresql://db/cat");
    }
}
