//! A stage table's declared `CHECK` conditions, evaluated on each row where the batch is
//! made ([`RowChecks`]).
//!
//! A batch is computed on the runtime's threads and its rows are written by one writer
//! thread, which bounds the cheap stages' runs: SQLite evaluating every row's checks there
//! cost the weather stage 6 % of its instructions (docs/performance.md, "Checks where the
//! rows are made"). The runner evaluates them on the batch's thread instead, and a row that
//! breaks one becomes its frame's failure, with the column, the value and the condition
//! (in the database the broken check failed the batch's transaction, and with it the run).
//! Where every check the catalogue's table holds is one evaluated here, the SQLite writer
//! leaves its own off (`catalogue::sqlite::checks`).
//!
//! The conditions are the forms the declarations use, over their own column:
//! `x BETWEEN a AND b`, `x >= a` (`>`, `<=`, `<`, `=`, `<>`), `x IN (a, b)`,
//! `length(x) = n`, joined by `AND` and `OR` and grouped by parentheses, with numbers and
//! `'text'` as literals. They are evaluated as SQLite evaluates them for a value of the
//! column's type: a NULL passes (a check fails only where it is false), a NaN is bound as
//! NULL and passes too, text compares byte for byte, and `length` counts the characters
//! before any NUL. A value of another type than its column's (a text in a `REAL` column)
//! fails where a condition reads it: a stage's bug, which SQLite would have stored
//! converted or as it came.

use super::{Column, SqlType, StageTable, Value};

/// A literal of a condition.
#[derive(Debug, Clone, PartialEq)]
enum Literal {
    /// A number, and its integer where it is one (compared exactly with integer values).
    Number(f64, Option<i64>),
    Text(String),
}

/// A comparison operator.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Op {
    Eq,
    Ne,
    Lt,
    Le,
    Gt,
    Ge,
}

impl Op {
    fn holds(self, ordering: std::cmp::Ordering) -> bool {
        use std::cmp::Ordering::{Equal, Greater, Less};
        match self {
            Op::Eq => ordering == Equal,
            Op::Ne => ordering != Equal,
            Op::Lt => ordering == Less,
            Op::Le => ordering != Greater,
            Op::Gt => ordering == Greater,
            Op::Ge => ordering != Less,
        }
    }
}

/// What a comparison compares: the column's value, or its length in characters.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Operand {
    Value,
    Length,
}

/// A parsed condition over one column.
#[derive(Debug, Clone, PartialEq)]
enum Condition {
    Compare(Operand, Op, Literal),
    Between(Literal, Literal),
    In(Vec<Literal>),
    And(Box<Condition>, Box<Condition>),
    Or(Box<Condition>, Box<Condition>),
}

/// A non-NULL value of a column, as a condition compares it.
#[derive(Clone, Copy)]
enum Operable<'a> {
    Integer(i64),
    Real(f64),
    Text(&'a str),
}

impl Condition {
    /// Whether the condition holds for a non-NULL `value` (every comparison of a non-NULL
    /// value with a literal is true or false, so `AND` and `OR` need no third value).
    fn holds(&self, value: Operable<'_>) -> bool {
        match self {
            Condition::Compare(Operand::Value, op, literal) => compare(value, literal).is_some_and(|o| op.holds(o)),
            Condition::Compare(Operand::Length, op, literal) => match value {
                Operable::Text(text) => {
                    // The characters before the first NUL: its bytes but UTF-8's continuation
                    // bytes (a `str` is valid UTF-8), in a plain loop.
                    let mut length = 0_i64;
                    for &byte in text.as_bytes() {
                        if byte == 0 {
                            break;
                        }
                        length += i64::from(byte & 0xC0 != 0x80);
                    }
                    compare(Operable::Integer(length), literal).is_some_and(|o| op.holds(o))
                }
                _ => false,
            },
            Condition::Between(low, high) => {
                compare(value, low).is_some_and(|o| Op::Ge.holds(o))
                    && compare(value, high).is_some_and(|o| Op::Le.holds(o))
            }
            // A text's words compared as bytes, which tells most apart by their lengths.
            Condition::In(list) => match value {
                Operable::Text(text) => list
                    .iter()
                    .any(|literal| matches!(literal, Literal::Text(word) if word.as_bytes() == text.as_bytes())),
                _ => list.iter().any(|literal| compare(value, literal) == Some(std::cmp::Ordering::Equal)),
            },
            Condition::And(a, b) => a.holds(value) && b.holds(value),
            Condition::Or(a, b) => a.holds(value) || b.holds(value),
        }
    }

    /// The literals' types suit the column's (numbers for a number column, text, or a
    /// length, for a text column): the only comparisons [`Condition::holds`] makes.
    fn suits(&self, ty: SqlType) -> bool {
        let number = matches!(ty, SqlType::Integer | SqlType::Real);
        let literal_suits = |operand: Operand, literal: &Literal| match (operand, literal) {
            (Operand::Value, Literal::Number(..)) => number,
            (Operand::Value, Literal::Text(_)) => ty == SqlType::Text,
            (Operand::Length, Literal::Number(..)) => ty == SqlType::Text,
            (Operand::Length, Literal::Text(_)) => false,
        };
        match self {
            Condition::Compare(operand, _, literal) => literal_suits(*operand, literal),
            Condition::Between(low, high) => literal_suits(Operand::Value, low) && literal_suits(Operand::Value, high),
            Condition::In(list) => list.iter().all(|literal| literal_suits(Operand::Value, literal)),
            Condition::And(a, b) | Condition::Or(a, b) => a.suits(ty) && b.suits(ty),
        }
    }
}

/// `value` against `literal`; `None` for a text against a number (never asked, see
/// [`Condition::suits`]).
fn compare(value: Operable<'_>, literal: &Literal) -> Option<std::cmp::Ordering> {
    match (value, literal) {
        (Operable::Integer(v), Literal::Number(_, Some(n))) => Some(v.cmp(n)),
        (Operable::Integer(v), Literal::Number(x, None)) => (v as f64).partial_cmp(x),
        (Operable::Real(v), Literal::Number(x, _)) => v.partial_cmp(x),
        (Operable::Text(v), Literal::Text(t)) => Some(v.as_bytes().cmp(t.as_bytes())),
        _ => None,
    }
}

/// `condition` with each `OR` of equalities (`x = 'a' OR x = 'b'`, the declarations' way to
/// list a category's words) read as the one `IN` list it means for a non-NULL value.
fn flattened(condition: Condition) -> Condition {
    fn listed(condition: &Condition) -> Option<Vec<Literal>> {
        match condition {
            Condition::Compare(Operand::Value, Op::Eq, literal) => Some(vec![literal.clone()]),
            Condition::In(list) => Some(list.clone()),
            _ => None,
        }
    }
    match condition {
        Condition::Or(a, b) => {
            let (a, b) = (flattened(*a), flattened(*b));
            match (listed(&a), listed(&b)) {
                (Some(mut list), Some(more)) => {
                    list.extend(more);
                    Condition::In(list)
                }
                _ => Condition::Or(Box::new(a), Box::new(b)),
            }
        }
        Condition::And(a, b) => Condition::And(Box::new(flattened(*a)), Box::new(flattened(*b))),
        other => other,
    }
}

/// A token of a condition.
#[derive(Debug, Clone, PartialEq)]
enum Token {
    Word(String),
    Number(f64, Option<i64>),
    Text(String),
    Op(Op),
    Open,
    Close,
    Comma,
}

fn tokens(sql: &str) -> Option<Vec<Token>> {
    let mut out = Vec::new();
    let chars: Vec<char> = sql.chars().collect();
    let mut i = 0;
    while i < chars.len() {
        let c = chars[i];
        match c {
            c if c.is_whitespace() => i += 1,
            '(' => (out.push(Token::Open), i += 1).1,
            ')' => (out.push(Token::Close), i += 1).1,
            ',' => (out.push(Token::Comma), i += 1).1,
            '\'' => {
                let mut text = String::new();
                i += 1;
                loop {
                    match chars.get(i)? {
                        '\'' if chars.get(i + 1) == Some(&'\'') => (text.push('\''), i += 2).1,
                        '\'' => break,
                        &c => (text.push(c), i += 1).1,
                    }
                }
                i += 1;
                out.push(Token::Text(text));
            }
            '=' => {
                i += if chars.get(i + 1) == Some(&'=') { 2 } else { 1 };
                out.push(Token::Op(Op::Eq));
            }
            '<' | '>' | '!' => {
                let next = chars.get(i + 1).copied();
                let (op, width) = match (c, next) {
                    ('<', Some('=')) => (Op::Le, 2),
                    ('<', Some('>')) | ('!', Some('=')) => (Op::Ne, 2),
                    ('<', _) => (Op::Lt, 1),
                    ('>', Some('=')) => (Op::Ge, 2),
                    ('>', _) => (Op::Gt, 1),
                    _ => return None,
                };
                out.push(Token::Op(op));
                i += width;
            }
            c if c.is_ascii_digit() || c == '-' || c == '.' => {
                let start = i;
                i += 1;
                while i < chars.len() && (chars[i].is_ascii_alphanumeric() || chars[i] == '.') {
                    i += 1;
                }
                let text: String = chars[start..i].iter().collect();
                let number: f64 = text.parse().ok().filter(|x: &f64| x.is_finite())?;
                out.push(Token::Number(number, text.parse::<i64>().ok()));
            }
            c if c.is_ascii_alphabetic() || c == '_' => {
                let start = i;
                while i < chars.len() && (chars[i].is_ascii_alphanumeric() || chars[i] == '_') {
                    i += 1;
                }
                out.push(Token::Word(chars[start..i].iter().collect()));
            }
            _ => return None,
        }
    }
    Some(out)
}

/// A recursive-descent reading of the condition's tokens, over `column` alone.
struct Parser<'a> {
    tokens: Vec<Token>,
    at: usize,
    column: &'a str,
}

impl Parser<'_> {
    fn next(&mut self) -> Option<Token> {
        let token = self.tokens.get(self.at).cloned();
        self.at += 1;
        token
    }
    fn peek_word(&self, word: &str) -> bool {
        matches!(self.tokens.get(self.at), Some(Token::Word(w)) if w.eq_ignore_ascii_case(word))
    }
    fn expect(&mut self, token: Token) -> Option<()> {
        (self.next()? == token).then_some(())
    }
    fn literal(&mut self) -> Option<Literal> {
        match self.next()? {
            Token::Number(x, n) => Some(Literal::Number(x, n)),
            Token::Text(t) => Some(Literal::Text(t)),
            _ => None,
        }
    }
    /// `or := and (OR and)*`
    fn or(&mut self) -> Option<Condition> {
        let mut condition = self.and()?;
        while self.peek_word("OR") {
            self.at += 1;
            condition = Condition::Or(Box::new(condition), Box::new(self.and()?));
        }
        Some(condition)
    }
    /// `and := predicate (AND predicate)*`
    fn and(&mut self) -> Option<Condition> {
        let mut condition = self.predicate()?;
        while self.peek_word("AND") {
            self.at += 1;
            condition = Condition::And(Box::new(condition), Box::new(self.predicate()?));
        }
        Some(condition)
    }
    /// `( or )`, `x BETWEEN a AND b`, `x IN (a, ...)`, `x OP a`, `length(x) OP n`.
    fn predicate(&mut self) -> Option<Condition> {
        let operand = match self.next()? {
            Token::Open => {
                let inner = self.or()?;
                self.expect(Token::Close)?;
                return Some(inner);
            }
            Token::Word(word) if word.eq_ignore_ascii_case("length") => {
                self.expect(Token::Open)?;
                match self.next()? {
                    Token::Word(word) if word.eq_ignore_ascii_case(self.column) => {}
                    _ => return None,
                }
                self.expect(Token::Close)?;
                Operand::Length
            }
            Token::Word(word) if word.eq_ignore_ascii_case(self.column) => Operand::Value,
            _ => return None,
        };
        match self.next()? {
            Token::Op(op) => Some(Condition::Compare(operand, op, self.literal()?)),
            Token::Word(word) if operand == Operand::Value && word.eq_ignore_ascii_case("BETWEEN") => {
                let low = self.literal()?;
                if !self.peek_word("AND") {
                    return None;
                }
                self.at += 1;
                Some(Condition::Between(low, self.literal()?))
            }
            Token::Word(word) if operand == Operand::Value && word.eq_ignore_ascii_case("IN") => {
                self.expect(Token::Open)?;
                let mut list = vec![self.literal()?];
                loop {
                    match self.next()? {
                        Token::Comma => list.push(self.literal()?),
                        Token::Close => break,
                        _ => return None,
                    }
                }
                Some(Condition::In(list))
            }
            _ => None,
        }
    }
}

/// `check` (a column's declared condition) parsed, if it is one of the forms above over the
/// column alone, with literals of the column's type.
fn parse(column: &Column, check: &str) -> Option<Condition> {
    let mut parser = Parser { tokens: tokens(check)?, at: 0, column: column.name };
    let condition = parser.or()?;
    (parser.at == parser.tokens.len() && condition.suits(column.ty)).then(|| flattened(condition))
}

/// `text` with each run of white space as one space: how two spellings of one condition
/// (a migration's and a declaration's) are told the same.
pub fn normalized(text: &str) -> String {
    text.split_whitespace().collect::<Vec<_>>().join(" ")
}

/// One column's condition, ready to evaluate.
#[derive(Debug)]
struct ColumnCheck {
    index: usize,
    condition: Condition,
    /// The declared text, [`normalized`].
    text: String,
}

/// The declared conditions of a stage table that are evaluated here, and those that are not
/// (left to the database alone).
#[derive(Debug)]
pub struct RowChecks {
    table: &'static StageTable,
    checks: Vec<ColumnCheck>,
    /// Declared conditions of a form not read here, as `column: condition`.
    unread: Vec<String>,
}

impl RowChecks {
    /// The checks of `table`'s declared columns.
    pub fn of(table: &'static StageTable) -> RowChecks {
        let mut checks = Vec::new();
        let mut unread = Vec::new();
        for (index, column) in table.columns.iter().enumerate() {
            let Some(check) = column.check else { continue };
            match parse(column, check) {
                Some(condition) => checks.push(ColumnCheck { index, condition, text: normalized(check) }),
                None => unread.push(format!("{}: {check}", column.name)),
            }
        }
        RowChecks { table, checks, unread }
    }

    /// Whether `condition` (a `CHECK`'s text, as a catalogue holds it) is one evaluated here.
    pub fn evaluates(&self, condition: &str) -> bool {
        let condition = normalized(condition);
        self.checks.iter().any(|check| check.text == condition)
    }

    /// The declared conditions of forms this module does not read (the database's alone).
    pub fn unread(&self) -> &[String] {
        &self.unread
    }

    /// Why `values` (a row in the declaration's order) may not be stored: the first value a
    /// condition reads that is of another type than its column's, or the first condition it
    /// breaks. `None`: it may. (The other columns' types are [`super::RowBuilder`]'s to
    /// check, in the stages' tests: a type is the code's, not the data's.)
    pub fn violation(&self, values: &[Value]) -> Option<String> {
        let columns = self.table.columns;
        if values.len() != columns.len() {
            return Some(format!("{} values for the {} columns of {}", values.len(), columns.len(), self.table.name));
        }
        for check in &self.checks {
            let column = &columns[check.index];
            let value = &values[check.index];
            let operable = match (value, column.ty) {
                (Value::Null, _) => continue,
                (Value::Real(v), SqlType::Real) if v.is_nan() => continue,
                (Value::Integer(v), SqlType::Integer) => Operable::Integer(*v),
                (Value::Real(v), SqlType::Real) => Operable::Real(*v),
                (Value::Text(text), SqlType::Text | SqlType::Json) => Operable::Text(text),
                (value, ty) => {
                    return Some(format!("{}.{}: {value:?} is not of its type {ty:?}", self.table.name, column.name));
                }
            };
            if !check.condition.holds(operable) {
                return Some(format!(
                    "{}.{} = {}: breaks CHECK ({})",
                    self.table.name,
                    column.name,
                    shown(value),
                    check.text
                ));
            }
        }
        None
    }
}

/// A value as a failure names it: SQL's spelling.
fn shown(value: &Value) -> String {
    match value {
        Value::Null => "NULL".into(),
        Value::Integer(v) => v.to_string(),
        Value::Real(v) => v.to_string(),
        Value::Text(text) => format!("'{}'", text.replace('\'', "''")),
        Value::Blob(bytes) => format!("a blob of {} bytes", bytes.len()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn column(ty: SqlType) -> Column {
        Column { name: "x", ty, required: false, check: None, label: None }
    }

    fn holds(ty: SqlType, check: &str, value: Value) -> bool {
        let condition = parse(&column(ty), check).unwrap_or_else(|| panic!("{check} not read"));
        let operable = match &value {
            Value::Integer(v) => Operable::Integer(*v),
            Value::Real(v) => Operable::Real(*v),
            Value::Text(t) => Operable::Text(t),
            other => panic!("{other:?}"),
        };
        condition.holds(operable)
    }

    #[test]
    fn each_form_reads_and_holds_as_sql_says() {
        use SqlType::{Integer, Real, Text};
        assert!(holds(Real, "x BETWEEN 0 AND 100", Value::Real(0.0)));
        assert!(holds(Real, "x BETWEEN 0 AND 100", Value::Real(100.0)));
        assert!(!holds(Real, "x BETWEEN 0 AND 100", Value::Real(100.000001)));
        assert!(!holds(Real, "x BETWEEN 0 AND 100", Value::Real(-1e-12)));
        assert!(holds(Integer, "x >= 0", Value::Integer(0)) && !holds(Integer, "x >= 0", Value::Integer(-1)));
        assert!(holds(Real, "x >= 0 AND x < 360", Value::Real(359.9)));
        assert!(!holds(Real, "x >= 0 AND x < 360", Value::Real(360.0)));
        assert!(holds(Integer, "x IN (0, 1)", Value::Integer(1)) && !holds(Integer, "x IN (0, 1)", Value::Integer(2)));
        assert!(holds(Text, "x IN ('a', 'b')", Value::Text("b".into())));
        assert!(!holds(Text, "x IN ('a', 'b')", Value::Text("B".into())));
        assert!(holds(Text, "x = 'day' OR x = 'dawn' OR x = 'dusk'", Value::Text("dusk".into())));
        assert!(!holds(Text, "x = 'day' OR x = 'dawn' OR x = 'dusk'", Value::Text("dusk ".into())));
        assert!(holds(Text, "length(x) = 7", Value::Text("ddddddé".into())));
        assert!(!holds(Text, "length(x) = 7", Value::Text("dddddd".into())));
        // SQLite's length stops at a NUL.
        assert!(holds(Text, "length(x) = 2", Value::Text("ab\0cd".into())));
        assert!(holds(Text, "x = 'it''s'", Value::Text("it's".into())));
        assert!(holds(Integer, "(x = 1 OR x = 2) AND x <> 2", Value::Integer(1)));
        assert!(!holds(Integer, "(x = 1 OR x = 2) AND x <> 2", Value::Integer(2)));
        assert!(holds(Real, "x BETWEEN -0.5 AND 0.5", Value::Real(-0.5)));
    }

    #[test]
    fn a_chain_of_equalities_is_read_as_its_list() {
        let text = |word: &str| Literal::Text(word.into());
        assert_eq!(
            parse(&column(SqlType::Text), "x = 'a' OR (x = 'b' OR x IN ('c')) OR x = 'd'"),
            Some(Condition::In(vec![text("a"), text("b"), text("c"), text("d")]))
        );
        // Only equalities: an AND, or another comparison, keeps its place.
        let number = |n: i64| Literal::Number(n as f64, Some(n));
        assert_eq!(
            parse(&column(SqlType::Integer), "(x = 1 OR x = 2) AND x <> 2"),
            Some(Condition::And(
                Box::new(Condition::In(vec![number(1), number(2)])),
                Box::new(Condition::Compare(Operand::Value, Op::Ne, number(2)))
            ))
        );
        assert_eq!(
            parse(&column(SqlType::Integer), "x = 1 OR x > 5"),
            Some(Condition::Or(
                Box::new(Condition::Compare(Operand::Value, Op::Eq, number(1))),
                Box::new(Condition::Compare(Operand::Value, Op::Gt, number(5)))
            ))
        );
    }

    #[test]
    fn forms_not_read_here_are_refused() {
        for check in [
            "x IS NULL OR json_valid(x)",
            "y >= 0",
            "x >= y",
            "x BETWEEN 0",
            "x IN ()",
            "x >= 0 extra",
            "length(y) = 7",
            "x = 'open",
            "x >= 1e400",
        ] {
            assert_eq!(parse(&column(SqlType::Real), check), None, "{check}");
        }
        // Literals of another type than the column's.
        assert_eq!(parse(&column(SqlType::Real), "x = 'a'"), None);
        assert_eq!(parse(&column(SqlType::Text), "x >= 0"), None);
        assert_eq!(parse(&column(SqlType::Real), "length(x) = 3"), None);
    }

    static TABLE: StageTable = StageTable {
        name: "t",
        columns: &[
            Column::real("share").check("share BETWEEN 0 AND 1"),
            Column::text("code").required().check("length(code) = 2"),
            Column::text("doc").check("doc IS NULL OR json_valid(doc)"),
        ],
        needs: &[],
        measures: &[],
        indexes: &[],
    };

    #[test]
    fn a_row_breaking_a_condition_or_its_types_is_told_why() {
        let checks = RowChecks::of(&TABLE);
        assert_eq!(checks.unread(), ["doc: doc IS NULL OR json_valid(doc)"]);
        assert!(checks.evaluates("share   BETWEEN 0\n AND 1") && !checks.evaluates("share BETWEEN 0 AND 2"));
        assert!(!checks.evaluates("doc IS NULL OR json_valid(doc)"));
        let row = |share: Value, code: &str| vec![share, Value::Text(code.into()), Value::Null];
        assert_eq!(checks.violation(&row(Value::Real(0.5), "ab")), None);
        // NULL, and NaN (which SQLite binds as NULL), pass.
        assert_eq!(checks.violation(&row(Value::Null, "ab")), None);
        assert_eq!(checks.violation(&row(Value::Real(f64::NAN), "ab")), None);
        assert_eq!(
            checks.violation(&row(Value::Real(1.5), "ab")).as_deref(),
            Some("t.share = 1.5: breaks CHECK (share BETWEEN 0 AND 1)")
        );
        assert_eq!(
            checks.violation(&row(Value::Real(0.5), "a'b")).as_deref(),
            Some("t.code = 'a''b': breaks CHECK (length(code) = 2)")
        );
        assert_eq!(
            checks.violation(&row(Value::Integer(1), "ab")).as_deref(),
            Some("t.share: Integer(1) is not of its type Real")
        );
        assert!(checks.violation(&[Value::Null]).is_some_and(|why| why.contains("1 values for the 3 columns")));
    }
}
